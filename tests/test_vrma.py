"""format=vrma: the VRM Animation writer (runtime/vrma.py), its mapping table, the Khronos validator, the service
route, and a real consumer: three.js + @pixiv/three-vrm + @pixiv/three-vrm-animation in headless Chromium playing
our VRMA on a VRM 1.0 avatar (tests/support/vrm_model.py)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import httpx
import numpy as np
import pytest

from imitator.assets import default_model_dir
from imitator.face.arkit import ARKIT_NAMES
from imitator.face.emotion import PROTOTYPES, emotion_weights, parse_emotion
from imitator.face.gestures import head_rotations
from imitator.runtime import vrma
from imitator.runtime.glb_io import unpack_glb
from support.service import KEY_A, KEY_B, auth, running_server, settings_for
from support.vrm_model import minimal_vrm

REPO = Path(__file__).resolve().parent.parent
DEV = REPO / "tests" / "data" / "real_speech_dev"
CLIP = "common_voice_en_17770420"
_I = {n: i for i, n in enumerate(ARKIT_NAMES)}


def validate(path: Path) -> dict:
    if shutil.which("node") is None or not (REPO / "node_modules" / "gltf-validator").exists():
        pytest.fail("the Khronos validator is part of the test set-up (npm ci)")
    r = subprocess.run(["node", str(REPO / "tests" / "gltf_validate.mjs"), str(path)], capture_output=True, text=True)
    return json.loads(r.stdout)["issues"]


def play(vrm_path: Path, vrma_path: Path, times: list[float]) -> dict:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None or not (REPO / "node_modules" / "@pixiv" / "three-vrm-animation").exists():
        pytest.fail("chromium, playwright-core and @pixiv/three-vrm(-animation) are part of the set-up (make setup)")
    r = subprocess.run(
        ["node", str(REPO / "tests" / "vrma_consumer.mjs"), str(vrm_path), str(vrma_path), chromium, json.dumps(times)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert lines, r.stderr
    res = json.loads(lines[-1])
    assert res["error"] is None, res["error"]
    return res


def at(values: dict, t: float) -> dict:
    """The consumer's values at time t (JSON keys are JavaScript's number strings: 0 for 0.0)."""
    return next(v for k, v in values.items() if abs(float(k) - t) < 1e-9)


# ---------------------------------------------------------------- the mapping


def test_mouth_presets_share_the_aperture_by_vowel():
    T = 4
    arkit = np.zeros((T, 52), np.float32)
    vis = np.zeros((T, 15), np.float32)
    V = {n: i for i, n in enumerate(vrma.OCULUS_VISEMES)}
    vis[0, V["aa"]] = 1.0  # an open a
    vis[1, V["PP"]] = 0.9  # a closure, a little e left in the probabilities
    vis[1, V["E"]] = 0.1
    vis[2, V["ou"]], vis[2, V["oh"]] = 0.6, 0.2
    vis[3, V["SS"]] = 1.0  # no vowel at all
    gap = np.array([vrma.GAP_FULL_MM * 1.5, 0.0, vrma.GAP_FULL_MM / 2, vrma.GAP_FULL_MM / 4])
    m = vrma.mouth_presets(arkit, vis, gap)
    assert set(m) == {"aa", "ih", "ou", "ee", "oh"}
    total = sum(m.values())
    assert np.allclose(total, [1.0, 0.0, 0.5, 0.25])  # the presets add up to the clipped aperture
    assert m["aa"][0] == 1.0 and m["ee"][1] == 0.0
    assert np.isclose(m["ou"][2], 0.5 * 0.75) and np.isclose(m["oh"][2], 0.5 * 0.25)
    assert m["aa"][3] == 0.25  # an open mouth without a vowel is an aa
    # without the mesh's gap: jawOpen - mouthClose
    arkit[:, _I["jawOpen"]] = vrma.APERTURE_FULL
    arkit[1, _I["mouthClose"]] = vrma.APERTURE_FULL
    m2 = vrma.mouth_presets(arkit, vis)
    assert np.allclose(sum(m2.values()), [1, 0, 1, 1])
    with pytest.raises(ValueError, match="frames"):
        vrma.mouth_presets(arkit, vis, gap[:2])


def test_blinks_split_into_both_and_one_sided():
    arkit = np.zeros((3, 52), np.float32)
    arkit[:, _I["eyeBlinkLeft"]] = [1.0, 0.6, 0.0]
    arkit[:, _I["eyeBlinkRight"]] = [1.0, 0.2, 0.7]
    b = vrma.blink_presets(arkit)
    assert np.allclose(b["blink"], [1.0, 0.2, 0.0])
    assert np.allclose(b["blinkLeft"], [0.0, 0.4, 0.0]) and np.allclose(b["blinkRight"], [0.0, 0.0, 0.7])


def test_emotion_intensities_blend_as_the_emotion_layer_does():
    spec = [
        {"t": 0.0, "emotion": "joy", "intensity": 0.8},
        {"t": 1.0, "emotion": "anger"},
        {"t": 2.0, "valence": -0.6, "arousal": -0.4},
    ]
    keys = parse_emotion(spec)
    T, fps = 90, 30
    inten = vrma.emotion_intensities(keys, T, fps)
    # the layer is linear in the intensities: sum over emotions of intensity x prototype = emotion_weights
    rebuilt = np.zeros((T, 52))
    for e, curve in inten.items():
        for ch, x in PROTOTYPES[e].items():
            rebuilt[:, _I[ch]] += curve * x
    assert np.abs(np.clip(rebuilt, 0, 1) - emotion_weights(keys, T, fps)).max() < 1e-5
    assert inten["joy"][0] == pytest.approx(0.8) and inten["anger"][35] == pytest.approx(1.0)
    assert inten["sadness"][-1] > 0.3
    preset, custom = vrma.expression_tracks(np.zeros((T, 52), np.float32), fps, emotion=keys)
    assert np.array_equal(preset["happy"], inten["joy"]) and np.array_equal(preset["angry"], inten["anger"])
    assert "relaxed" not in preset and set(custom) == set(vrma.EMOTION_CUSTOM)
    assert set(vrma.expression_tracks(np.zeros((T, 52), np.float32), fps)[0]) == {
        "aa", "ih", "ou", "ee", "oh", "blink", "blinkLeft", "blinkRight",
    }  # fmt: skip


def test_head_quaternions_are_the_gesture_rotations():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    pose = rng.uniform(-30, 30, (50, 3))
    q = vrma.head_quaternions(pose)
    assert np.allclose(Rotation.from_quat(q).as_matrix(), head_rotations(pose), atol=1e-5)
    assert (np.einsum("ij,ij->i", q[1:], q[:-1]) >= 0).all()  # one hemisphere frame to frame


def test_docs_show_the_mapping_table():
    text = (REPO / "docs" / "vrm.md").read_text()
    for name, source in vrma.VRM_MAPPING.items():
        assert f"| `{name}` | {source} |" in text, name


def test_the_vrma_reads_back_and_passes_the_khronos_validator(tmp_path):
    T = 40
    rng = np.random.default_rng(1)
    arkit = rng.uniform(0, 1, (T, 52)).astype(np.float32)
    pose = np.stack([np.linspace(-10, 10, T), np.zeros(T), np.ones(T)], 1)
    data = vrma.write_vrma(arkit, 30, head_pose=pose, emotion="joy")
    back = vrma.read_vrma(data)
    assert np.allclose(back["times"], np.arange(T) / 30)
    assert np.allclose(back["expressions"]["happy"], 1.0) and np.allclose(back["head"], vrma.head_quaternions(pose))
    path = tmp_path / "a.vrma"
    path.write_bytes(data)
    issues = validate(path)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues
    with pytest.raises(ValueError, match="head_pose"):
        vrma.write_vrma(arkit, 30, head_pose=pose[:3])
    with pytest.raises(ValueError, match="ARKit"):
        vrma.write_vrma(arkit[:, :10], 30)


def test_render_carries_the_living_faces_head_and_blinks():
    from imitator.face.gestures import GestureConfig
    from imitator.runtime.audio import decode_audio
    from imitator.runtime.inference import AnimateOptions, Runtime
    from imitator.runtime.outputs import EXTENSIONS, FORMATS, MEDIA_TYPES, render

    assert "vrma" in FORMATS and EXTENSIONS["vrma"] == "vrma" and MEDIA_TYPES["vrma"] == "model/gltf-binary"
    rt = Runtime.load(default_model_dir())
    audio = decode_audio(DEV / f"{CLIP}.wav", max_seconds=None)
    speech = rt.animate(audio)
    plain = vrma.read_vrma(render("vrma", speech))
    assert plain["head"] is None and len(plain["times"]) == speech.num_frames
    living = rt.animate(audio, None, AnimateOptions(gestures=GestureConfig(seed=0)))
    v = vrma.read_vrma(render("vrma", living))
    assert np.allclose(v["head"], vrma.head_quaternions(living.head_pose), atol=1e-6)
    blink = v["expressions"]["blink"]
    assert living.blinks and blink.max() > 0.8  # the gesture layer's blinks reach the blink preset
    assert max(b.frame for b in living.blinks) < len(blink)
    assert "happy" not in v["expressions"] or float(np.max(v["expressions"]["happy"])) == 0.0
    # the request's emotion rides on the Animation, so the VRMA's emotion presets follow it
    joyful = rt.animate(audio, None, AnimateOptions(emotion=parse_emotion({"emotion": "joy", "intensity": 0.7})))
    happy = vrma.read_vrma(render("vrma", joyful))["expressions"]["happy"]
    assert np.allclose(happy, 0.7, atol=1e-4)


# ---------------------------------------------------------------- through the service, into three-vrm


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = settings_for(tmp_path_factory.mktemp("vrma"), default_model_dir(), workers=0)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=120) as c:
        yield url, c


def test_api_vrma_route(server):
    _, c = server
    wav = (DEV / f"{CLIP}.wav").read_bytes()
    r = c.post("/v1/animations", headers=auth(KEY_A), files={"audio": ("a.wav", wav)}, data={"format": "vrma"})
    assert r.status_code == 201, r.text
    url = r.json()["urls"]["vrma"]
    assert url.endswith(".vrma")
    got = c.get(url, headers=auth(KEY_A))
    assert got.status_code == 200 and got.headers["content-type"].startswith("model/gltf-binary")
    assert "VRMC_vrm_animation" in unpack_glb(got.content)[0]["extensionsUsed"]
    assert c.get(url, headers=auth(KEY_B)).status_code == 404
    assert c.get(url.replace(".vrma", ".glb"), headers=auth(KEY_A)).status_code == 404


@pytest.mark.browser
def test_three_vrm_plays_our_vrma(server, tmp_path):
    _, c = server
    meta = json.loads((DEV / f"{CLIP}.json").read_text())
    wav = (DEV / f"{CLIP}.wav").read_bytes()
    r = c.post(
        "/v1/animations",
        headers=auth(KEY_A),
        files={"audio": ("a.wav", wav)},
        data={"format": "vrma", "text": meta["text"]},
    )
    assert r.status_code == 201, r.text
    path = tmp_path / "speech.vrma"
    path.write_bytes(c.get(r.json()["urls"]["vrma"], headers=auth(KEY_A)).content)
    issues = validate(path)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues
    vrm = tmp_path / "avatar.vrm"
    vrm.write_bytes(minimal_vrm())
    phones = meta["phones"]
    opens = [(a + b) / 2 for p, a, b in phones if p in ("AA", "AE", "AO", "AW", "AY") and b - a >= 0.06]
    # each m/b/p: the animation's frames inside the phone (the lips seal during it, then release into the vowel)
    bilabials = [(a, b) for p, a, b in phones if p in ("M", "B", "P")]
    closes = [[k / 30 for k in range(int(np.ceil(a * 30)), int(b * 30) + 1)] for a, b in bilabials]
    assert opens and closes and all(closes)
    res = play(vrm, path, opens + [t for ts in closes for t in ts])
    assert {"aa", "ih", "ou", "ee", "oh", "blink", "blinkLeft", "blinkRight"} <= set(res["presets"])
    assert not [w for w in res["warnings"] if "VRMAnimationLoaderPlugin" in w or "createVRMAnimationClip" in w]
    vals = res["values"]
    for t in opens:
        v = at(vals, t)
        assert v["aa"] > 0.6, (t, v)
        assert v["morph_aa"] == pytest.approx(v["aa"], abs=1e-4)  # the avatar's aa target follows the expression
    for ts in closes:
        mouth = [(at(vals, t)["aa"], sum(at(vals, t)[p] for p in ("aa", "ih", "ou", "ee", "oh"))) for t in ts]
        assert min(m[0] for m in mouth) < 0.15 and min(m[1] for m in mouth) < 0.2, (ts, mouth)


@pytest.mark.browser
def test_three_vrm_turns_the_head_as_the_pose_says(tmp_path):
    T = 30
    yaw = np.linspace(0, 20, T)  # positive: the face turns towards the avatar's left (+X)
    pitch = np.where(np.arange(T) >= 20, 10.0, 0.0)  # positive: the nose tips down
    pose = np.stack([yaw, pitch, np.zeros(T)], 1)
    path = tmp_path / "head.vrma"
    path.write_bytes(vrma.write_vrma(np.zeros((T, 52), np.float32), 30, head_pose=pose))
    vrm = tmp_path / "avatar.vrm"
    vrm.write_bytes(minimal_vrm())
    times = [0.0, 10 / 30, 19 / 30, 29 / 30]
    res = play(vrm, path, times)
    assert "Normalized_head.quaternion" in res["tracks"]
    for t in times:
        f = round(t * 30)
        fwd = np.array(at(res["values"], t)["headForward"])
        want = head_rotations(pose[f : f + 1])[0] @ np.array([0.0, 0.0, 1.0])
        assert np.allclose(fwd, want, atol=1e-3), (t, fwd, want)
    last = np.array(at(res["values"], times[-1])["headForward"])
    assert last[0] > 0.3 and last[1] < -0.15  # turned to +X, looking down
