"""The user's own character: POST /v1/characters and POST /v1/animations with character_id (runtime/character.py,
service/routes/characters.py). The character is made in real Blender 4.2 headless (tests/support/
blender_character.py: a UV sphere, not our topology, with ARKit-, CC4- and unknown-named shape keys under a
"Head" empty); what we return passes the Khronos validator and three.js plays it with the expected targets high
at the expected phones; another key cannot use it; bad uploads are 422s."""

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
from imitator.runtime import character as ch
from imitator.runtime.glb_io import pack_glb, unpack_glb
from support.service import KEY_A, KEY_B, auth, running_server, settings_for

REPO = Path(__file__).resolve().parent.parent
DEV = REPO / "tests" / "data" / "real_speech_dev"
CLIP = "common_voice_en_17770420"
_I = {n: i for i, n in enumerate(ARKIT_NAMES)}


def test_the_add_on_ships_the_runtimes_name_table():
    """One table: the Blender add-on cannot import imitator, so it carries the same file (runtime/rig_names.py)."""
    runtime = (REPO / "runtime" / "rig_names.py").read_bytes()
    assert (REPO / "integrations" / "blender" / "imitator_blender" / "names.py").read_bytes() == runtime


def blender_glb(tmp: Path, *flags: str) -> bytes:
    if importlib.util.find_spec("bpy") is None:
        pytest.fail("bpy is not installed: `make bpy` installs Blender 4.2 as a Python module (make test does)")
    out = tmp / ("plain.glb" if flags else "character.glb")
    r = subprocess.run(
        [sys.executable, str(REPO / "tests" / "support" / "blender_character.py"), str(out), *flags],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0 and out.exists(), r.stderr[-2000:]
    return out.read_bytes()


@pytest.fixture(scope="module")
def glb(tmp_path_factory) -> bytes:
    return blender_glb(tmp_path_factory.mktemp("character"))


def validate(data: bytes, tmp: Path) -> dict:
    if shutil.which("node") is None or not (REPO / "node_modules" / "gltf-validator").exists():
        pytest.fail("the Khronos validator is part of the test set-up (npm ci)")
    path = tmp / "v.glb"
    path.write_bytes(data)
    r = subprocess.run(["node", str(REPO / "tests" / "gltf_validate.mjs"), str(path)], capture_output=True, text=True)
    return json.loads(r.stdout)["issues"]


# ---------------------------------------------------------------- runtime/character.py


@pytest.mark.slow
def test_inspect_finds_the_driven_targets_and_the_head(glb):
    info = ch.inspect_character(glb)
    assert info.vertices != 468  # not our topology
    s = info.summary()
    assert s["driven"] == {
        "jawOpen": "arkit",
        "mouthClose": "arkit",
        "mouthPressLeft": "arkit",
        "mouthPressRight": "arkit",
        "eyeBlinkLeft": "arkit",
        "Mouth_Smile_L": "cc4",
    }
    assert s["unmatched"] == ["custom_wrinkle"] and s["head_node"] == "Head" and s["meshes"] == 1


@pytest.mark.slow
def test_animate_keeps_the_character_and_adds_our_track(glb, tmp_path):
    T = 45
    rng = np.random.default_rng(0)
    arkit = rng.uniform(0, 1, (T, 52)).astype(np.float32)
    pose = np.stack([np.linspace(0, 15, T), np.zeros(T), np.zeros(T)], 1)
    out = ch.animate_character(glb, arkit, 30, head_pose=pose)
    before, blob0 = unpack_glb(glb)
    after, blob1 = unpack_glb(out)
    assert blob1[: len(blob0)] == blob0  # their bytes, untouched; ours appended
    assert after["meshes"] == before["meshes"] and after["accessors"][: len(before["accessors"])] == before["accessors"]
    anim = after["animations"][-1]
    assert anim["name"] == "imitator_speech@30fps"
    paths = sorted(c["target"]["path"] for c in anim["channels"])
    assert paths == ["rotation", "weights"]
    head = next(i for i, n in enumerate(after["nodes"]) if n.get("name") == "Head")
    assert any(c["target"] == {"node": head, "path": "rotation"} for c in anim["channels"])
    # the weights channel: each target's source, by name; the unmatched target stays at 0
    w = next(c for c in anim["channels"] if c["target"]["path"] == "weights")
    acc = after["accessors"][anim["samplers"][w["sampler"]]["output"]]
    bv = after["bufferViews"][acc["bufferView"]]
    names = after["meshes"][after["nodes"][w["target"]["node"]]["mesh"]]["extras"]["targetNames"]
    vals = np.frombuffer(blob1, np.float32, acc["count"], bv["byteOffset"]).reshape(T, len(names))
    col = {n: vals[:, k] for k, n in enumerate(names)}
    assert np.allclose(col["jawOpen"], arkit[:, _I["jawOpen"]]) and np.allclose(col["custom_wrinkle"], 0)
    assert np.allclose(col["Mouth_Smile_L"], arkit[:, _I["mouthSmileLeft"]])
    issues = validate(out, tmp_path)
    assert issues["numErrors"] == 0, issues
    # the head track: the pose's rotation about the head (an identity rest here): a yaw of 15 deg at the end
    r = next(c for c in anim["channels"] if c["target"]["path"] == "rotation")
    qa = after["accessors"][anim["samplers"][r["sampler"]]["output"]]
    q = np.frombuffer(blob1, np.float32, qa["count"] * 4, after["bufferViews"][qa["bufferView"]]["byteOffset"])
    assert np.allclose(q.reshape(T, 4)[-1], [0, np.sin(np.radians(7.5)), 0, np.cos(np.radians(7.5))], atol=1e-5)


@pytest.mark.slow
def test_bad_characters_are_refused_with_the_reason(glb, tmp_path):
    def refused(data: bytes, match: str, **limits) -> None:
        with pytest.raises(ch.CharacterError, match=match):
            ch.inspect_character(data, ch.CharacterLimits(**limits) if limits else None)

    refused(b"not a glb at all, just text", "magic")
    refused(glb[: len(glb) // 2], "header says")
    refused(glb, "at most 1000 are accepted", max_bytes=1000)
    refused(glb, "morph targets; at most 3", max_targets=3)
    refused(blender_glb(tmp_path, "--no-arkit"), "no morph target has an ARKit name")
    doc, blob = unpack_glb(glb)
    unnamed = json.loads(json.dumps(doc))
    del unnamed["meshes"][0]["extras"]
    refused(pack_glb(unnamed, blob), "have no names")
    outside = json.loads(json.dumps(doc))
    outside["bufferViews"][0]["byteLength"] = len(blob) * 2
    refused(pack_glb(outside, blob), "outside the binary chunk")
    external = json.loads(json.dumps(doc))
    external["buffers"][0]["uri"] = "mesh.bin"
    refused(pack_glb(external, blob), "external uri")


# ---------------------------------------------------------------- through the service, into three.js


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = settings_for(tmp_path_factory.mktemp("characters"), default_model_dir(), workers=0)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=120) as c:
        yield url, c


def animate(c, key: str, **data):
    wav = (DEV / f"{CLIP}.wav").read_bytes()
    return c.post("/v1/animations", headers=auth(key), files={"audio": ("a.wav", wav)}, data=data)


@pytest.mark.slow
def test_characters_api(server, glb, tmp_path):
    _, c = server
    r = c.post("/v1/characters", headers=auth(KEY_A), files={"glb": ("me.glb", glb)}, data={"name": "me"})
    assert r.status_code == 201, r.text
    body = r.json()
    cid = body["id"]
    assert r.headers["location"] == f"/v1/characters/{cid}"
    assert body["name"] == "me" and body["head_node"] == "Head" and body["driven"]["jawOpen"] == "arkit"
    assert body["unmatched"] == ["custom_wrinkle"] and body["size_bytes"] == len(glb)
    assert c.get(f"/v1/characters/{cid}", headers=auth(KEY_A)).json() == body
    assert [x["id"] for x in c.get("/v1/characters", headers=auth(KEY_A)).json()["characters"]] == [cid]
    # another key can neither see it nor animate it
    assert c.get(f"/v1/characters/{cid}", headers=auth(KEY_B)).status_code == 404
    assert c.get("/v1/characters", headers=auth(KEY_B)).json()["characters"] == []
    other = animate(c, KEY_B, character_id=cid)
    assert other.status_code == 404 and other.json()["type"].endswith(":unknown-character"), other.text
    # a character comes back as a GLB only
    npz = animate(c, KEY_A, character_id=cid, format="npz")
    assert npz.status_code == 422 and "format=glb" in npz.json()["detail"]
    # bad uploads: 422 with the reason
    for data, why in [(b"hello", "magic"), (blender_glb(tmp_path, "--no-arkit"), "no morph target has an ARKit")]:
        bad = c.post("/v1/characters", headers=auth(KEY_A), files={"glb": ("x.glb", data)})
        assert bad.status_code == 422 and why in bad.json()["detail"], bad.text
        assert bad.headers["content-type"].startswith("application/problem+json")
    gone = c.post("/v1/characters", headers=auth(KEY_A), files={"glb": ("me.glb", glb)}).json()["id"]
    assert c.delete(f"/v1/characters/{gone}", headers=auth(KEY_A)).status_code == 204
    assert c.get(f"/v1/characters/{gone}", headers=auth(KEY_A)).status_code == 404
    assert animate(c, KEY_A, character_id=gone).status_code == 404


@pytest.mark.slow
@pytest.mark.browser
def test_three_js_plays_the_users_character(server, glb, tmp_path):
    url, c = server
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None or not (REPO / "node_modules" / "playwright-core").exists():
        pytest.fail("chromium and playwright-core are part of the test set-up (make setup)")
    cid = c.post("/v1/characters", headers=auth(KEY_A), files={"glb": ("me.glb", glb)}).json()["id"]
    meta = json.loads((DEV / f"{CLIP}.json").read_text())
    r = animate(c, KEY_A, character_id=cid, text=meta["text"])
    assert r.status_code == 201, r.text
    out = c.get(r.json()["urls"]["glb"], headers=auth(KEY_A)).content
    issues = validate(out, tmp_path)
    assert issues["numErrors"] == 0, issues
    doc, _ = unpack_glb(out)
    assert doc["meshes"] == unpack_glb(glb)[0]["meshes"]  # their mesh and targets
    assert {ch_["target"]["path"] for ch_ in doc["animations"][-1]["channels"]} == {"weights", "rotation"}
    path = tmp_path / "mine.glb"
    path.write_bytes(out)
    phones = meta["phones"]
    opens = [(a + b) / 2 for p, a, b in phones if p in ("AA", "AE", "AO", "AW", "AY") and b - a >= 0.06]
    closes = [a + 0.4 * (b - a) for p, a, b in phones if p in ("M", "B", "P")]
    res = subprocess.run(
        ["node", str(REPO / "tests" / "arkit_consumer.mjs"), url, str(path), chromium, json.dumps(opens + closes)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    got = json.loads([ln for ln in res.stdout.splitlines() if ln.startswith("{")][-1])
    assert got["error"] is None, got["error"]
    assert set(got["names"]) == {
        "jawOpen", "mouthClose", "mouthPressLeft", "mouthPressRight", "eyeBlinkLeft", "Mouth_Smile_L", "custom_wrinkle",
    }  # fmt: skip
    vals = got["values"]

    def at(t):
        return next(v for k, v in vals.items() if abs(float(k) - t) < 1e-9)

    open_jaw = [at(t)["jawOpen"] for t in opens]
    assert min(open_jaw) > 0.3, open_jaw
    for t in closes:
        v = at(t)
        assert max(v["mouthClose"], v["mouthPressLeft"], v["mouthPressRight"]) > 0.2, (t, v)
        assert v["jawOpen"] < 0.6 * max(open_jaw), (t, v, max(open_jaw))
