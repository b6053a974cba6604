"""The living face offline, end to end: the runtime's gestures and emotion (runtime/living.py) on the shipped model,
every output format, the request fields, the CLI and the API (the real server)."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from benchmarks.real_speech import load_speech_dir
from imitator.assets import default_model_dir
from imitator.face import mediapipe_mesh as mm
from imitator.face.arkit import ARKIT_NAMES, LIVE_LINK_EXTRA
from imitator.face.emotion import EMOTIONS, EmotionError, parse_emotion
from imitator.face.gestures import GestureConfig, GestureConfigError, NonverbalStyle, head_rotations
from imitator.face.lip_phones import BILABIALS, score_clip
from imitator.face.topology import lip_distance
from imitator.runtime.audio import decode_audio
from imitator.runtime.blendshapes import ArkitSolver
from imitator.runtime.gltf import head_pivot, head_quaternions, read_glb_animation
from imitator.runtime.inference import AnimateOptions, Runtime
from imitator.runtime.living import arkit_weights, emotion_from_field, gestures_from_field, with_style
from imitator.runtime.outputs import FORMATS, render
from support.service import KEY_A, auth, running_server, settings_for

ROOT = Path(__file__).resolve().parent.parent
DEV = ROOT / "tests" / "data" / "real_speech_dev"
CLIP = "common_voice_en_17770420"
FPS = 30
RENDERS = [(f, "basis") for f in FORMATS] + [("glb", "arkit")]


@pytest.fixture(scope="module")
def runtime():
    return Runtime.load(default_model_dir(), threads=1)


@pytest.fixture(scope="module")
def clip():
    return next(c for c in load_speech_dir(DEV) if c.name == CLIP)


@pytest.fixture(scope="module")
def speech(runtime, clip):
    return runtime.animate(clip.audio)


@pytest.fixture(scope="module")
def living(runtime, clip):
    return runtime.animate(clip.audio, None, AnimateOptions(gestures=GestureConfig(seed=0)))


def all_bytes(anim, solver=None):
    return {(f, t): render(f, anim, solver=solver, targets=t) for f, t in RENDERS}


# ---------------------------------------------------------------- off = today's bytes; determinism


def test_off_reproduces_the_speech_only_bytes_in_every_format(runtime, clip, speech):
    today = all_bytes(speech)
    for options in (
        AnimateOptions(gestures=GestureConfig(enabled=False)),
        AnimateOptions(gestures=GestureConfig(enabled=False, seed=7, head=2.0), emotion=[]),
        AnimateOptions(emotion=parse_emotion("neutral")),
        AnimateOptions(emotion=parse_emotion({"emotion": "joy", "intensity": 0.0})),
    ):
        anim = runtime.animate(clip.audio, None, options)
        assert anim.layer is None and anim.head_pose is None and anim.blinks is None
        got = all_bytes(anim)
        assert [k for k in today if got[k] != today[k]] == [], options


def test_same_seed_same_bytes_and_another_seed_other_blinks(runtime, clip, living):
    again = runtime.animate(clip.audio, None, AnimateOptions(gestures=GestureConfig(seed=0)))
    a, b = all_bytes(living), all_bytes(again)
    assert [k for k in a if a[k] != b[k]] == []
    other = runtime.animate(clip.audio, None, AnimateOptions(gestures=GestureConfig(seed=1)))
    assert not np.array_equal(other.head_pose, living.head_pose)
    assert render("glb", other) != a[("glb", "basis")]


def test_gestures_change_every_format_but_the_visemes_and_phones(speech, living):
    today, now = all_bytes(speech), all_bytes(living)
    assert {k for k in today if today[k] != now[k]} == {k for k in RENDERS if k[0] not in ("visemes", "phones")}


def test_gestures_leave_the_speech_lips_exactly(speech, living):
    np.testing.assert_allclose(
        lip_distance(living.vertices, living.inner_lip_pair),
        lip_distance(speech.vertices, speech.inner_lip_pair),
        atol=1e-6,
    )
    assert np.array_equal(living.speech_vertices, speech.vertices)
    np.testing.assert_allclose(living.reconstruct(), living.vertices, atol=2e-6)


# ---------------------------------------------------------------- the mesh: blinks and brows in the vertices


def test_blinks_close_the_lids_in_the_mesh_output(living):
    z = np.load(io.BytesIO(render("npz", living)))
    v, frames = z["vertices"], z["blink_frames"]
    assert frames.size >= 1 and list(frames) == [b.frame for b in living.blinks]
    for up, lo in (mm.RIGHT_EYELID_PAIR, mm.LEFT_EYELID_PAIR):
        gap = np.linalg.norm(v[:, up] - v[:, lo], axis=-1) * 1000
        assert np.median(gap) > 8.0  # open between blinks
        for f in frames:
            win = gap[f : f + 12]
            if f + 12 > len(gap):
                continue
            closed = win < 1.0
            runs = np.diff(np.flatnonzero(np.diff(np.r_[0, closed.astype(int), 0])))[::2]
            assert closed.any() and runs.max() >= 2, (f, np.round(win, 2))  # < 1 mm for >= 2 frames at 30 fps


def test_npz_carries_head_pose_gaze_and_the_pivot(living):
    z = np.load(io.BytesIO(render("npz", living)))
    T = living.num_frames
    assert z["head_pose"].shape == (T, 3) and z["gaze"].shape == (T, 4) and z["head_pivot"].shape == (3,)
    np.testing.assert_array_equal(z["head_pose"], living.head_pose)
    rms = float(np.sqrt(((z["head_pose"] - z["head_pose"].mean(0)) ** 2).sum(1).mean()))
    assert 0.3 < rms < 10, rms  # a few degrees
    # the head pose is rigid and separate: the vertices are not rotated
    np.testing.assert_array_equal(z["vertices"], living.vertices)


# ---------------------------------------------------------------- GLB: named layer targets, head on the node


def test_glb_names_the_layer_targets_and_turns_the_node(living, tmp_path):
    data = render("glb", living)
    doc = json.loads(data[20 : 20 + int.from_bytes(data[12:16], "little")])
    names = doc["meshes"][0]["extras"]["targetNames"]
    K0 = 64
    assert names[:K0] == [f"basis_{k:02d}" for k in range(K0)]
    assert names[K0:] == living.info["layer_channels"] and "eyeBlinkLeft" in names
    channels = doc["animations"][0]["channels"]
    assert [(c["target"]["node"], c["target"]["path"]) for c in channels] == [
        (0, "weights"),
        (0, "rotation"),
        (0, "translation"),
    ]
    assert all(s["interpolation"] == "LINEAR" for s in doc["animations"][0]["samplers"])
    g = read_glb_animation(data)
    assert g["weights"].shape == (living.num_frames, len(names))
    # the quaternions are R = Ry(yaw) Rx(pitch) Rz(roll); the translation turns the mesh about the pivot
    q = head_quaternions(living.head_pose)
    x, y, z, w = q.T
    R = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    np.testing.assert_allclose(R, head_rotations(living.head_pose), atol=1e-9)
    assert doc["extras"]["head_pivot"] == pytest.approx(list(head_pivot(living.template)), abs=1e-6)
    for targets in ("basis", "arkit"):
        p = tmp_path / f"living-{targets}.glb"
        p.write_bytes(render("glb", living, targets=targets))
        r = subprocess.run(
            ["node", str(ROOT / "tests" / "gltf_validate.mjs"), str(p)], capture_output=True, text=True, timeout=120
        )
        issues = json.loads(r.stdout)["issues"]
        assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues


def test_glb_arkit_targets_carry_the_eye_and_brow_shapes_only_with_a_layer(speech, living):
    on, off = (
        read_glb_animation(render("glb", living, targets="arkit")),
        read_glb_animation(render("glb", speech, targets="arkit")),
    )
    i = ARKIT_NAMES.index("eyeBlinkLeft")
    assert np.abs(off["targets"][i]).max() == 0 and np.abs(on["targets"][i]).max() > 1e-3
    assert on["weights"][:, i].max() > 0.8


# ---------------------------------------------------------------- ARKit JSON and Live Link


def test_arkit_json_has_live_eye_and_brow_channels_and_the_pose(speech, living):
    doc = json.loads(render("arkit", living))
    w = np.asarray(doc["frames"])
    col = {n: w[:, i] for i, n in enumerate(doc["names"])}
    assert col["eyeBlinkLeft"].max() > 0.8 and col["eyeBlinkRight"].max() > 0.8
    assert max(col[n].max() for n in ("eyeLookOutLeft", "eyeLookInLeft", "eyeLookUpLeft", "eyeLookDownLeft")) > 0.02
    np.testing.assert_allclose(doc["head_pose"], living.head_pose, atol=1e-4)
    np.testing.assert_allclose(doc["gaze"], living.gaze, atol=1e-4)
    assert "degrees" in doc["head_pose_convention"]
    assert "head_pose" not in json.loads(render("arkit", speech))


def test_livelink_has_head_and_eye_rotations_in_radians(living):
    rows = list(csv.reader(io.StringIO(render("livelink", living).decode())))
    head = rows[0]
    assert head[-9:] == list(LIVE_LINK_EXTRA)
    vals = np.array([[float(x) for x in r[-9:]] for r in rows[1:]])
    h, g = np.radians(living.head_pose), np.radians(living.gaze)
    np.testing.assert_allclose(vals[:, 0], -h[:, 0], atol=2e-6)  # HeadYaw: Live Link's sign, towards its right
    np.testing.assert_allclose(vals[:, 1], h[:, 1], atol=2e-6)  # HeadPitch: nose down positive
    np.testing.assert_allclose(vals[:, 2], -h[:, 2], atol=2e-6)
    np.testing.assert_allclose(vals[:, 3], -g[:, 0], atol=2e-6)  # LeftEyeYaw
    np.testing.assert_allclose(vals[:, 4], -g[:, 1], atol=2e-6)  # LeftEyePitch: looking down positive
    np.testing.assert_allclose(vals[:, 6:8], -g[:, 2:4], atol=2e-6)
    assert np.abs(vals[:, [5, 8]]).max() == 0  # eye roll: none
    assert np.abs(vals[:, :3]).max() > np.radians(0.5)


# ---------------------------------------------------------------- emotion keeps the closures


def closure_hits(clip, anim):
    s = score_clip(clip.name, lip_distance(anim.vertices, anim.inner_lip_pair) * 1000, clip.phones)
    return s.closures, s.closures_hit, s.open_vowels, s.open_vowels_hit


@pytest.mark.parametrize("emotion", EMOTIONS[1:])
def test_each_emotion_at_intensity_1_keeps_closures_and_open_vowels(runtime, clip, speech, emotion):
    anim = runtime.animate(
        clip.audio, None, AnimateOptions(gestures=GestureConfig(), emotion=parse_emotion(f"{emotion}"))
    )
    n, hits, n_open, open_hits = closure_hits(clip, anim)
    n0, hits0, _, open0 = closure_hits(clip, speech)
    assert n == n0 > 0 and hits >= hits0 and open_hits >= open0, (emotion, hits, hits0, open_hits, open0)
    # the ARKit output: at every m/b/p the speech's mouthClose/mouthPress hold, and the ARKit rig's lips stay as
    # closed as the speech-only solve's (the layer's lip-parting channels fade there)
    solver = ArkitSolver()
    w, B = arkit_weights(anim, solver)
    w0, B0 = solver.weights(speech)

    def rig(w, B):
        return lip_distance(anim.template[None] + np.einsum("tk,kvc->tvc", w, B), anim.inner_lip_pair) * 1000

    g, g0 = rig(w, B), rig(w0, B0)
    seals = [ARKIT_NAMES.index(n) for n in ("mouthClose", "mouthPressLeft", "mouthPressRight")]

    def seal(w, f):
        return float(w[f][:, seals].max())

    for p, a, b in clip.phones:
        if p.upper().rstrip("012") in BILABIALS:
            f = slice(int(a * FPS), int(np.ceil(b * FPS)) + 1)
            assert seal(w, f) >= seal(w0, f) - 1e-6 and seal(w, f) > 0.2, (emotion, p, a)
            assert g[f].min() <= g0[f].min() + 0.25, (emotion, p, a, g[f].min(), g0[f].min())


def test_the_emotion_is_in_every_mesh_and_arkit_output(runtime, clip):
    anim = runtime.animate(clip.audio, None, AnimateOptions(emotion=emotion_from_field("joy:0.8")))
    assert anim.head_pose is None and "mouthSmileLeft" in anim.info["layer_channels"]
    w = np.asarray(json.loads(render("arkit", anim))["frames"])
    assert np.median(w[:, ARKIT_NAMES.index("cheekSquintLeft")]) >= 0.5  # 0.7 x 0.8 over the speech's own
    g = read_glb_animation(render("glb", anim))
    assert g["target_names"][-1] == "cheekSquintRight"


# ---------------------------------------------------------------- the profile's non-verbal style


def test_a_profiles_measured_style_drives_the_gestures(tmp_path):
    from imitator.face.nonverbal import save_style

    calm = NonverbalStyle(blink_rate_per_min=8.0, head_rms_deg=1.0)
    save_style(tmp_path, calm, {"blink_rate_per_min": {"source": "measured", "method": "eyelid gap"}})
    assert with_style(GestureConfig(), tmp_path).style == calm
    assert with_style(GestureConfig(), None).style == NonverbalStyle()
    assert with_style(GestureConfig(), tmp_path / "nothing-here").style == NonverbalStyle()  # no file: generic
    mine = NonverbalStyle(blink_rate_per_min=30.0)
    assert with_style(GestureConfig(style=mine), tmp_path).style == mine  # an explicit style wins


# ---------------------------------------------------------------- the request fields


def test_gesture_and_emotion_fields_parse_and_name_the_bad_field():
    assert gestures_from_field(None) == GestureConfig() == gestures_from_field("on")
    assert gestures_from_field("off").enabled is False
    assert gestures_from_field('{"seed": 5, "head": 0.5}') == GestureConfig(seed=5, head=0.5)
    assert emotion_from_field("joy:0.25") == parse_emotion({"emotion": "joy", "intensity": 0.25})
    assert emotion_from_field(None) == [] == emotion_from_field("neutral")
    keys = emotion_from_field('[{"t": 0, "emotion": "joy"}, {"t": 2, "emotion": "anger", "intensity": 0.4}]')
    assert [k.t for k in keys] == [0.0, 2.0]
    for bad, field in [
        ('{"seed": -1}', "gestures.seed"),
        ('{"seed": 1.5}', "gestures.seed"),
        ('{"head": 9}', "gestures.head"),
        ('{"enabled": "yes"}', "gestures.enabled"),
        ('{"speed": 1}', "gestures.speed"),
        ("sometimes", "gestures"),
        ("[1, 2]", "gestures"),
    ]:
        with pytest.raises(GestureConfigError) as e:
            gestures_from_field(bad)
        assert e.value.field == field, bad
    for bad, field in [
        ("happy", "emotion.emotion"),
        ("joy:2", "emotion.intensity"),
        ("joy:lots", "emotion.intensity"),
        ('{"valence": 0.5}', "emotion"),
        ('{"valence": 2, "arousal": 0}', "emotion.valence"),
        ('[{"t": 1, "emotion": "joy"}, {"t": 0.5, "emotion": "joy"}]', "emotion[1].t"),
        ("[{bad", "emotion"),
    ]:
        with pytest.raises(EmotionError) as e:
            emotion_from_field(bad)
        assert e.value.field == field, bad


# ---------------------------------------------------------------- the API (real server) and the CLI


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = settings_for(tmp_path_factory.mktemp("living"), default_model_dir(), workers=0)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=120) as c:
        yield url, c


def post(c, **data):
    wav = (DEV / f"{CLIP}.wav").read_bytes()
    return c.post("/v1/animations", headers=auth(KEY_A), files={"audio": ("a.wav", wav)}, data=data)


def fetch(c, r):
    assert r.status_code == 201, r.text
    out = r.json()
    return c.get(out["urls"][out["format"]], headers=auth(KEY_A)).content


@pytest.mark.parametrize(
    "data, slug, field",
    [
        ({"gestures": '{"seed": -3}'}, "invalid-gestures", "gestures.seed"),
        ({"gestures": '{"blink_rate": "fast"}'}, "invalid-gestures", "gestures.blink_rate"),
        ({"gestures": "maybe"}, "invalid-gestures", "gestures"),
        ({"gestures": '{"wobble": 1}'}, "invalid-gestures", "gestures.wobble"),
        ({"emotion": "glee"}, "invalid-emotion", "emotion.emotion"),
        ({"emotion": "joy:1.5"}, "invalid-emotion", "emotion.intensity"),
        ({"emotion": '[{"t": 0, "emotion": "joy"}, {"t": 0, "emotion": "fear"}]'}, "invalid-emotion", "emotion[1].t"),
        ({"emotion": '{"valence": 0.2, "arousal": "high"}'}, "invalid-emotion", "emotion.arousal"),
    ],
)
def test_bad_living_face_fields_are_a_422_naming_the_field(server, data, slug, field):
    _, c = server
    r = post(c, format="arkit", **data)
    assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem+json"), r.text
    body = r.json()
    assert body["type"].endswith(":" + slug) and field in body["detail"], body
    assert body["errors"][0]["field"] == field


def test_api_default_is_gestures_on_off_is_speech_only_and_requests_repeat_bytes(server, runtime, speech):
    _, c = server
    samples = decode_audio((DEV / f"{CLIP}.wav").read_bytes(), max_seconds=None)
    base = runtime.animate(samples)
    for fmt in FORMATS:
        off = fetch(c, post(c, format=fmt, gestures="off"))
        assert off == render(fmt, base), fmt
    r = post(c, format="npz")
    assert r.json()["living_face"] == {
        "gestures": True,
        "seed": 0,
        "emotion": False,
        "blinks": r.json()["living_face"]["blinks"],
    }
    assert post(c, format="visemes", gestures="off").json()["living_face"] is None
    default = fetch(c, r)
    z = np.load(io.BytesIO(default))
    assert "head_pose" in z and z["blink_frames"].size >= 1
    expected = runtime.animate(samples, None, AnimateOptions(gestures=GestureConfig(seed=0)))
    assert default == render("npz", expected)
    req = {"format": "glb", "gestures": '{"seed": 11, "head": 0.5, "blink_rate": 2}', "emotion": "sadness:0.7"}
    assert fetch(c, post(c, **req)) == fetch(c, post(c, **req))


@pytest.mark.slow
def test_cli_flags(tmp_path):
    wav = DEV / f"{CLIP}.wav"
    cli = [sys.executable, "-m", "imitator", "animate", str(wav)]

    def run(*a):
        return subprocess.run([*cli, *a], capture_output=True, text=True, timeout=300, cwd=ROOT)

    r = run("--out", str(tmp_path / "a.npz"), "--seed", "4", "--emotion", "surprise:0.5", "--head", "0.5")
    assert r.returncode == 0, r.stderr
    z = np.load(tmp_path / "a.npz")
    assert "head_pose" in z and "eyeWideLeft" in list(z["arkit_names"])
    r = run("--out", str(tmp_path / "b.npz"), "--no-gestures")
    assert r.returncode == 0 and "head_pose" not in np.load(tmp_path / "b.npz")
    keys = tmp_path / "keys.json"
    keys.write_text(json.dumps([{"t": 0, "emotion": "joy"}, {"t": 1.0, "emotion": "fear", "intensity": 0.5}]))
    assert run("--out", str(tmp_path / "c.csv"), "--emotion-file", str(keys)).returncode == 0
    bad = run("--out", str(tmp_path / "d.csv"), "--emotion", "glee")
    assert bad.returncode == 2 and "emotion.emotion" in bad.stderr
    bad = run("--out", str(tmp_path / "d.csv"), "--blink-rate", "5")
    assert bad.returncode == 2 and "gestures.blink_rate" in bad.stderr
    bad = run("--out", str(tmp_path / "d.csv"), "--emotion", "joy", "--valence", "0.3", "--arousal", "0.1")
    assert bad.returncode == 2
    assert not (tmp_path / "d.csv").exists()
