"""ARKit-52 blendshapes, visemes and Live Link: the targets, the solver, every output format, and a real
consumer (three.js's GLTFLoader in headless Chromium) reading our ARKit GLB by name."""

from __future__ import annotations

import csv
import io
import json
import shutil
import subprocess
from pathlib import Path

import httpx
import numpy as np
import pytest

from imitator.assets import default_model_dir
from imitator.face.arkit import ARKIT_NAMES, LIVE_LINK_EXTRA, LIVE_LINK_NAMES, MOVED, build_arkit_basis
from imitator.face.topology import default_topology, lip_distance
from imitator.runtime.blendshapes import OCULUS_VISEMES, ArkitSolver, rebuild, solve_weights
from imitator.runtime.formats import arkit_document, livelink_csv, timecode, visemes_document
from imitator.runtime.outputs import render
from support.service import KEY_A, auth, running_server, settings_for

REPO = Path(__file__).resolve().parent.parent
DEV = REPO / "tests" / "data" / "real_speech_dev"
CLIP = "common_voice_en_17770420"


@pytest.fixture(scope="module")
def targets():
    return build_arkit_basis(default_topology().template)


def test_names_are_arkits_52_in_apples_order():
    assert len(ARKIT_NAMES) == 52 == len(set(ARKIT_NAMES))
    assert ARKIT_NAMES[:2] == ("eyeBlinkLeft", "eyeLookDownLeft") and ARKIT_NAMES[17] == "jawOpen"
    assert ARKIT_NAMES[-1] == "tongueOut"
    assert {n[0].lower() + n[1:] for n in LIVE_LINK_NAMES} == set(ARKIT_NAMES)
    assert LIVE_LINK_NAMES[14:19] == ("JawForward", "JawRight", "JawLeft", "JawOpen", "MouthClose")


def test_targets_move_what_the_mesh_can_show(targets):
    moved = np.abs(targets).reshape(52, -1).max(1) > 0
    assert [n for n, m in zip(ARKIT_NAMES, moved, strict=True) if m] == [n for n in ARKIT_NAMES if n in MOVED]
    assert not any(moved[i] for i, n in enumerate(ARKIT_NAMES) if n.startswith(("eye", "brow", "nose", "tongue")))
    tpl = default_topology()

    def gap(d):
        return float(lip_distance((tpl.template + d)[None], tpl.inner_lip_pair)[0]) * 1000

    i = ARKIT_NAMES.index
    assert gap(targets[i("jawOpen")]) > 10  # the mouth opens
    half = 0.5 * targets[i("jawOpen")]
    assert gap(half + targets[i("mouthClose")]) < 0.5 * gap(half)  # mouthClose closes it again
    left = targets[i("mouthSmileLeft")][:, 0]
    assert left[tpl.mouth_corners[1]] > 1e-3 > abs(left[tpl.mouth_corners[0]])  # the subject's left corner only


def test_solver_recovers_known_weights_within_bounds():
    rng = np.random.default_rng(0)
    B = rng.normal(0, 1e-3, (20, 60, 3))
    w = np.clip(rng.uniform(-0.3, 1.3, (1, 20)), 0, 1).repeat(50, 0)  # some weights sit on the bounds
    got = solve_weights(rebuild(w, B), B, iterations=3000)
    assert got.shape == (50, 20) and got.min() >= 0 and got.max() <= 1
    assert np.abs(got - w).max() < 1e-3
    # unreachable targets are clipped to the box, not extrapolated
    assert solve_weights(rebuild(np.full((5, 20), 2.0), B), B).max() <= 1.0


def test_the_prepared_solve_gives_the_same_weights_with_either_dct(monkeypatch):
    """A stream's blocks (3-30 frames) take the DCT along time as a matrix product, long clips through
    scipy: the same transform, so the same weights; and a solver prepares each template's solve once."""
    import imitator.runtime.blendshapes as bs

    rng = np.random.default_rng(2)
    B = rng.normal(0, 1e-3, (12, 50, 3))
    fit_weights = rng.uniform(0.5, 2.0, 50)
    fit = bs.WeightFit(B, fit_weights)
    for T in (1, 3, 15, 40):
        d = rebuild(rng.uniform(0, 1, (T, 12)), B) + rng.normal(0, 2e-4, (T, 50, 3))
        dense = fit.solve(d)
        monkeypatch.setattr(bs, "DENSE_DCT_MAX", 0)
        through_scipy = bs.WeightFit(B, fit_weights).solve(d)  # a fresh fit: the dense step is kept per length
        monkeypatch.undo()
        assert dense.shape == (T, 12) and np.abs(dense - through_scipy).max() < 1e-6, T
        assert np.abs(dense).max() > 0.1
    template = default_topology().template
    solver = ArkitSolver()
    assert solver.fit(template) is solver.fit(template.copy())
    assert solver.fit(template) is not solver.fit(template + 1e-3)


def test_solver_smooths_in_time():
    rng = np.random.default_rng(1)
    B = rng.normal(0, 1e-3, (6, 40, 3))
    w = (0.5 + 0.3 * np.sin(np.linspace(0, 6, 200)))[:, None].repeat(6, 1)
    noisy = rebuild(w, B) + rng.normal(0, 3e-4, (200, 40, 3))
    rough, smooth = solve_weights(noisy, B, smooth=0.0), solve_weights(noisy, B, smooth=0.5)

    def tv(x):
        return np.abs(np.diff(x, axis=0)).sum()

    assert tv(smooth) < 0.5 * tv(rough) and np.abs(smooth - w).mean() < np.abs(rough - w).mean()


@pytest.fixture(scope="module")
def animation():
    from imitator.runtime.animator import Animator
    from imitator.runtime.audio import decode_audio

    return Animator(default_model_dir()).animate(decode_audio(DEV / f"{CLIP}.wav", max_seconds=None))


def test_rebuilt_motion_keeps_the_lips(animation):
    w, B = ArkitSolver().weights(animation)
    rebuilt = animation.template[None] + rebuild(w, B)
    lips = default_topology().lip_vertices
    err_mm = np.linalg.norm(rebuilt[:, lips] - animation.vertices[:, lips], axis=-1).mean() * 1000
    assert err_mm < 0.5, err_mm
    g_pred = lip_distance(animation.vertices, animation.inner_lip_pair) * 1000
    g_reb = lip_distance(rebuilt, animation.inner_lip_pair) * 1000
    assert np.abs(g_pred - g_reb).max() < 1.0


def test_formats(animation):
    w, _ = ArkitSolver().weights(animation)
    doc = arkit_document(w, 30)
    assert doc["names"] == list(ARKIT_NAMES) and np.array(doc["frames"]).shape == (animation.num_frames, 52)
    assert doc["timecodes"][1] == "00:00:00:01.001" and timecode(31, 30) == "00:00:01:01.001"
    rows = list(csv.reader(io.StringIO(livelink_csv(w, 30))))
    assert rows[0] == ["Timecode", "BlendShapeCount", *LIVE_LINK_NAMES, *LIVE_LINK_EXTRA] and len(rows[0]) == 63
    assert len(rows) == animation.num_frames + 1 and rows[2][:2] == ["00:00:00:01.001", "61"]
    jaw = rows[0].index("JawOpen")
    assert abs(float(rows[10][jaw]) - w[9, ARKIT_NAMES.index("jawOpen")]) < 1e-5
    assert all(float(x) == 0.0 for x in rows[10][-9:])
    v = visemes_document(animation)
    assert v["names"] == list(OCULUS_VISEMES) and len(v["names"]) == 15
    f = np.array(v["frames"])
    assert f.shape == (animation.num_frames, 15) and np.allclose(f.sum(1), 1, atol=1e-3)
    segs = v["segments"]
    assert segs[0]["start"] == 0 and abs(segs[-1]["end"] - animation.duration) < 1e-3
    assert all(a["end"] == b["start"] for a, b in zip(segs, segs[1:], strict=False))
    assert any(s["viseme"] == "PP" for s in segs)
    z = np.load(io.BytesIO(render("npz", animation)))
    assert z["arkit"].shape == (animation.num_frames, 52) and list(z["arkit_names"]) == list(ARKIT_NAMES)


@pytest.mark.parametrize("targets_kind", ["basis", "arkit"])
def test_glbs_have_normals_fps_and_pass_the_khronos_validator(animation, targets_kind, tmp_path):
    from imitator.runtime.gltf import read_glb_animation

    data = render("glb", animation, targets=targets_kind)
    g = read_glb_animation(data)
    names = g["target_names"]
    assert (names == list(ARKIT_NAMES)) if targets_kind == "arkit" else names[0] == "basis_00"
    import pygltflib

    gl = pygltflib.GLTF2.load_from_bytes(data)
    prim = gl.meshes[0].primitives[0]
    assert prim.attributes.NORMAL is not None and all("NORMAL" in t for t in prim.targets)
    assert gl.asset.extras["fps"] == 30 and gl.animations[0].name == "speech@30fps"
    if shutil.which("node") is None or not (REPO / "node_modules" / "gltf-validator").exists():
        pytest.fail("the Khronos validator is part of the test set-up (npm ci)")
    path = tmp_path / "a.glb"
    path.write_bytes(data)
    r = subprocess.run(["node", str(REPO / "tests" / "gltf_validate.mjs"), str(path)], capture_output=True, text=True)
    issues = json.loads(r.stdout)["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues


# ---------------------------------------------------------------- through the service, and into three.js


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = settings_for(tmp_path_factory.mktemp("arkit"), default_model_dir(), workers=0)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=120) as c:
        yield url, c


def post(c, **data):
    wav = (DEV / f"{CLIP}.wav").read_bytes()
    r = c.post("/v1/animations", headers=auth(KEY_A), files={"audio": ("a.wav", wav)}, data=data)
    assert r.status_code == 201, r.text
    return r.json()


@pytest.mark.parametrize(
    "fmt, ext, media",
    [("arkit", "json", "application/json"), ("livelink", "csv", "text/csv"), ("visemes", "json", "application/json")],
)
def test_api_formats(server, fmt, ext, media):
    _, c = server
    out = post(c, format=fmt)
    url = out["urls"][fmt]
    assert url.endswith("." + ext)
    r = c.get(url, headers=auth(KEY_A))
    assert r.status_code == 200 and r.headers["content-type"].startswith(media)
    if fmt == "livelink":
        assert r.text.startswith("Timecode,BlendShapeCount,EyeBlinkLeft")
    else:
        assert r.json()["names"][0] in ("eyeBlinkLeft", "sil")
    other = ".csv" if ext == "json" else ".json"
    assert c.get(url.replace("." + ext, other), headers=auth(KEY_A)).status_code == 404


@pytest.mark.browser
def test_three_js_reads_the_arkit_glb_by_name(server, tmp_path):
    url, c = server
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None or not (REPO / "node_modules" / "playwright-core").exists():
        pytest.fail("chromium and playwright-core are part of the test set-up (make setup)")
    text = json.loads((DEV / f"{CLIP}.json").read_text())["text"]
    out = post(c, format="glb", targets="arkit", text=text)
    glb = tmp_path / "arkit.glb"
    glb.write_bytes(c.get(out["urls"]["glb"], headers=auth(KEY_A)).content)
    phones = json.loads((DEV / f"{CLIP}.json").read_text())["phones"]
    opens = [(a + b) / 2 for p, a, b in phones if p in ("AA", "AE", "AO", "AW", "AY") and b - a >= 0.06]
    closes = [a + 0.4 * (b - a) for p, a, b in phones if p in ("M", "B", "P")]
    r = subprocess.run(
        ["node", str(REPO / "tests" / "arkit_consumer.mjs"), url, str(glb), chromium, json.dumps(opens + closes)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    res = json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("{")][-1])
    assert res["error"] is None, res["error"]
    assert set(res["names"]) == set(ARKIT_NAMES) and res["hasNormals"] and res["morphNormals"] and res["fps"] == 30
    vals = res["values"]

    def at(t):
        return vals[str(t) if str(t) in vals else repr(t)]

    open_jaw = [at(t)["jawOpen"] for t in opens]
    assert max(open_jaw) > 0.2
    for t in closes:
        v = at(t)
        # the lips are sealed by mouthClose / mouthPress; the jaw stays below the open vowels' (the model
        # coarticulates: a closure between open vowels keeps about half their jaw opening)
        assert max(v["mouthClose"], v["mouthPressLeft"], v["mouthPressRight"]) > 0.2, (t, v)
        assert v["jawOpen"] < 0.5 and v["jawOpen"] < 0.6 * max(open_jaw), (t, v, max(open_jaw))


@pytest.mark.browser
def test_three_js_sees_blinks_a_turning_head_and_closures_under_an_emotion(server, tmp_path):
    url, c = server
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None or not (REPO / "node_modules" / "playwright-core").exists():
        pytest.fail("chromium and playwright-core are part of the test set-up (make setup)")
    out = post(c, format="glb", targets="arkit", gestures='{"seed": 0}', emotion="joy:1")
    glb = tmp_path / "living.glb"
    glb.write_bytes(c.get(out["urls"]["glb"], headers=auth(KEY_A)).content)
    phones = json.loads((DEV / f"{CLIP}.json").read_text())["phones"]
    closes = [a + 0.4 * (b - a) for p, a, b in phones if p in ("M", "B", "P")]
    frames = [round(k / 30, 4) for k in range(out["frames"])]
    r = subprocess.run(
        ["node", str(REPO / "tests" / "arkit_consumer.mjs"), url, str(glb), chromium, json.dumps(frames + closes)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    res = json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("{")][-1])
    assert res["error"] is None, res["error"]
    vals = {round(float(k), 4): v for k, v in res["values"].items()}  # JS writes 0.0 as "0"

    def at(t):
        return vals[round(t, 4)]

    blink = [at(t)["eyeBlinkLeft"] for t in frames]
    assert max(blink) > 0.8 and min(blink) < 0.3, (max(blink), min(blink))  # the lids close, and open again
    q = np.array([at(t)["quaternion"] for t in frames])
    angle = np.degrees(2 * np.arccos(np.clip(np.abs(q @ q[0]), 0, 1)))
    assert angle.max() > 0.5, angle.max()  # the head node turns over the clip
    for t in closes:
        v = at(t)
        assert max(v["mouthClose"], v["mouthPressLeft"], v["mouthPressRight"]) > 0.2, (t, v)
