"""The Blender add-on (integrations/blender/), tested in real Blender 4.2 running headless (bpy from PyPI,
installed by `make bpy`, which `make test` depends on).

The name matching and the HTTP client are plain Python and run fast. The slow tests install the zipped
add-on the way a user does (Preferences > Add-ons > Install), build a sphere with ARKit-, CC4- and
Ready Player Me-named shape keys and one unknown key, run the operator on a real speech clip (through the
local CLI, then through a real server) and read the keyframes back from Blender's F-curves.

Blender runs in a subprocess (this file, run as a script): bpy is one Blender per process, and its bundled
libraries stay out of the test process.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
ADDON = REPO / "integrations" / "blender" / "imitator_blender"
DEV = REPO / "tests" / "data" / "real_speech_dev"
CLIP = "common_voice_en_17770420"  # "We usually parked our motorcycles near to this building."
OPEN_VOWELS = ("AA", "AE", "AO", "AW", "AY")
CLOSURES = ("M", "B", "P")

# The test character's shape keys: ARKit names in three spellings, CC4 names, Ready Player Me's extras and
# visemes, and one name no table knows.
SHAPE_KEYS = [
    "jawOpen",
    "mouthClose",
    "MouthPressLeft",
    "mouth_press_right",
    "eyeBlinkLeft",
    "mouthFunnel",
    "Mouth_Smile_L",
    "Eye_Blink_R",
    "Mouth_Pucker_Up_L",
    "mouthOpen",
    "viseme_PP",
    "Tail_Wag",
]
UNKNOWN = "Tail_Wag"


def _load(name: str):
    """names.py / client.py without the package's __init__ (which imports bpy)."""
    spec = importlib.util.spec_from_file_location(f"imitator_blender_{name}", ADDON / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


names = _load("names")
client = _load("client")


# ---------------------------------------------------------------- name matching (no Blender)


def test_the_add_ons_arkit_names_are_the_runtimes():
    from imitator.face.arkit import ARKIT_NAMES

    assert names.ARKIT_NAMES == tuple(ARKIT_NAMES)


def test_names_match_case_insensitively_and_through_the_rig_tables():
    p = names.plan(
        [
            "Basis",
            "JawOpen",
            "mouth_close",
            "jawOpen.001",
            "blendShape1.mouthPressLeft",
            "Eye_Blink_L",
            "Mouth_Funnel_Down_R",
            "CTRL_expressions_mouthLipsTogetherUL",
            "CTRL_expressions_eyeLookLeftL",
            "Fcl_MTH_A",
            "Fcl_EYE_Close_R",
            "mouthSmile",
            "viseme_aa",
            "viseme_I",
            "Tail_Wag",
        ]
    )

    def one(a):
        return ((a, 1.0),)

    assert p.arkit["JawOpen"] == p.arkit["jawOpen.001"] == one("jawOpen") and p.rig["JawOpen"] == "arkit"
    assert p.arkit["mouth_close"] == one("mouthClose")
    assert p.arkit["blendShape1.mouthPressLeft"] == one("mouthPressLeft")
    assert p.arkit["Eye_Blink_L"] == one("eyeBlinkLeft") and p.rig["Eye_Blink_L"] == "cc4"
    assert p.arkit["Mouth_Funnel_Down_R"] == one("mouthFunnel")
    assert p.arkit["CTRL_expressions_mouthLipsTogetherUL"] == one("mouthClose")
    assert p.arkit["CTRL_expressions_eyeLookLeftL"] == one("eyeLookOutLeft")
    assert p.rig["CTRL_expressions_eyeLookLeftL"] == "metahuman"
    assert p.arkit["Fcl_MTH_A"] == one("jawOpen") and p.rig["Fcl_EYE_Close_R"] == "vroid"
    assert p.arkit["mouthSmile"] == (("mouthSmileLeft", 0.5), ("mouthSmileRight", 0.5))
    assert p.visemes == {"viseme_aa": "aa", "viseme_I": "ih"}
    assert p.unmatched == ["Tail_Wag"] and "Basis" not in p.rig
    assert "tongueOut" in p.arkit_unused and "jawOpen" not in p.arkit_unused and p.mouth_driven()
    assert not names.plan(["viseme_aa", "Fcl_EYE_Close_L"]).mouth_driven()


def test_every_table_entry_reads_real_arkit_channels_and_no_two_rigs_collide():
    seen = {}
    for rig, table in names.RIGS.items():
        for key, source in table.items():
            assert source and all(a in names.ARKIT_NAMES and 0 < w <= 1 for a, w in source), (rig, key)
            n = names.normalise(key)
            assert seen.setdefault(n, rig) == rig, f"{key} is in {seen[n]} and {rig}"
    assert set(names.VISEME_KEYS) == set(__import__("imitator.runtime.blendshapes", fromlist=["x"]).OCULUS_VISEMES)


def test_the_readme_lists_every_table_entry():
    readme = (ADDON.parent / "README.md").read_text()
    for rig, table in names.RIGS.items():
        for key in table:
            assert f"`{key.removeprefix('CTRL_expressions_')}`" in readme, (rig, key)


def test_a_combined_key_is_clipped_to_one():
    index = {n: i for i, n in enumerate(names.ARKIT_NAMES)}
    frame = [0.0] * 52
    frame[index["mouthSmileLeft"]], frame[index["mouthSmileRight"]] = 0.9, 0.5
    assert names.evaluate(names.READY_PLAYER_ME["mouthSmile"], frame, index) == pytest.approx(0.7)
    assert names.evaluate(((("jawOpen", 1.0), ("mouthClose", 1.0))), [1.0] * 52, index) == 1.0


# ---------------------------------------------------------------- the HTTP client against a real server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from imitator.assets import default_model_dir
    from support.service import running_server, settings_for

    s = settings_for(tmp_path_factory.mktemp("blender"), default_model_dir(), workers=0)
    with running_server(s) as url:
        yield url


def test_client_gets_arkit_json_and_explains_4xx(server):
    from support.service import KEY_A

    audio = DEV / f"{CLIP}.wav"
    doc = client.from_service(server, KEY_A, client.Request(audio=audio))
    assert doc["names"] == list(names.ARKIT_NAMES) and doc["fps"] == 30 and len(doc["frames"]) == doc["frame_count"]
    with pytest.raises(client.ImitatorError, match=r"HTTP 404 Unknown profile: unknown profile 'nope'"):
        client.from_service(server, KEY_A, client.Request(audio=audio, profile="nope"))
    with pytest.raises(client.ImitatorError, match=r"^HTTP 401"):
        client.from_service(server, "wrong-key", client.Request(audio=audio))
    with pytest.raises(client.ImitatorError, match=r"HTTP 422 .*audio"):
        client.from_service(server, KEY_A, client.Request(audio=DEV / "README.md"))
    with pytest.raises(client.ImitatorError, match="cannot reach the Imitator service"):
        client.from_service("http://127.0.0.1:9", KEY_A, client.Request(audio=audio), timeout=5)


def test_cli_errors_are_reported():
    with pytest.raises(client.ImitatorError, match="imitator CLI was not found"):
        client.from_cli("/nonexistent/imitator", client.Request(audio=DEV / f"{CLIP}.wav"))
    with pytest.raises(client.ImitatorError, match=r"imitator animate failed \(exit"):
        client.from_cli(str(REPO / ".venv" / "bin" / "imitator"), client.Request(audio=DEV / "README.md"))


# ---------------------------------------------------------------- in real Blender


def _zip_addon(dest: Path) -> Path:
    """What the README tells users to do: zip the imitator_blender folder."""
    z = dest / "imitator_blender.zip"
    with zipfile.ZipFile(z, "w") as f:
        for p in sorted(ADDON.rglob("*")):
            if p.is_file() and "__pycache__" not in p.parts:
                f.write(p, Path("imitator_blender") / p.relative_to(ADDON))
    return z


def _run_blender(tmp: Path, runs: list[dict]) -> list[dict]:
    if importlib.util.find_spec("bpy") is None:
        pytest.fail("bpy is not installed: `make bpy` installs Blender 4.2 as a Python module (make test does)")
    spec, out = tmp / "spec.json", tmp / "out.json"
    spec.write_text(json.dumps({"zip": str(_zip_addon(tmp)), "runs": runs}))
    user = tmp / "blender-user"  # the add-on installs here, not into the real ~/.config/blender
    env = {
        **os.environ,
        "BLENDER_USER_RESOURCES": str(user),
        "BLENDER_USER_CONFIG": str(user / "config"),
        "BLENDER_USER_SCRIPTS": str(user / "scripts"),
    }
    p = subprocess.run(
        [sys.executable, __file__, str(spec), str(out)], capture_output=True, text=True, env=env, timeout=600
    )
    assert p.returncode == 0 and out.exists(), p.stdout[-3000:] + p.stderr[-3000:]
    return json.loads(out.read_text())


def _cli_doc(tmp: Path) -> dict:
    """The reference: the project's runtime, through the same CLI the add-on calls."""
    out = tmp / "ref.json"
    subprocess.run(
        [
            str(REPO / ".venv" / "bin" / "imitator"),
            "animate",
            str(DEV / f"{CLIP}.wav"),
            "--out",
            str(out),
            "--format",
            "arkit",
        ],
        check=True,
        capture_output=True,
    )
    return json.loads(out.read_text())


def _segments(phones: tuple, n_frames: int = 10**6) -> list[range]:
    """30 fps frame ranges of the clip's phones of these kinds (pocketsphinx alignment)."""
    al = json.loads((DEV / f"{CLIP}.json").read_text())["phones"]
    return [range(int(s * 30), int(np.ceil(e * 30))) for ph, s, e in al if ph in phones and e * 30 < n_frames]


@pytest.mark.slow
def test_blender_keys_a_real_clip_through_the_local_cli(tmp_path):
    ref = _cli_doc(tmp_path)
    T = ref["frame_count"]
    [r] = _run_blender(tmp_path, [{"cli": str(REPO / ".venv" / "bin" / "imitator"), "audio": str(DEV / f"{CLIP}.wav")}])
    assert r["error"] is None, r["error"]
    assert r["addon_installed_from_zip"] and r["panel_registered"]
    assert r["fps"] == 30 and r["fps_base"] == 1.0
    assert (r["frame_start"], r["frame_end"]) == (1, T)
    rep = r["report"]
    assert rep["frames"] == T and rep["fps"] == 30
    assert rep["unmatched"] == [UNKNOWN]
    assert rep["keyed"]["Mouth_Smile_L"] == "cc4" and rep["keyed"]["jawOpen"] == "arkit"
    assert "viseme_PP" not in rep["keyed"] and rep["visemes_not_keyed"] == ["viseme_PP"]  # ARKit drives the mouth
    assert set(r["keyframes"]) == set(SHAPE_KEYS) - {UNKNOWN, "viseme_PP"}
    assert all(n == T for n in r["keyframes"].values()), r["keyframes"]
    assert r["interpolation"] == ["LINEAR"]
    # PyPI's bpy has no Audaspace, so no sound strip can be made there: the operator says so and still keys
    if r["audaspace"]:
        assert r["sound_strips"] == [f"{CLIP}.wav"] and rep["warnings"] == []
    else:
        assert r["sound_strips"] == [] and rep["warnings"] == [
            "no sound strip added: Error: Blender compiled without Audaspace support"
        ], rep["warnings"]

    # Blender's F-curves give back the runtime's weights, frame for frame (Blender frame t+1 = JSON frame t).
    got = {k: np.array(v) for k, v in r["values"].items()}
    w = np.array(ref["frames"])

    def col(n):
        return w[:, ref["names"].index(n)]

    for key, arkit in [
        ("jawOpen", "jawOpen"),
        ("mouthClose", "mouthClose"),
        ("MouthPressLeft", "mouthPressLeft"),
        ("mouth_press_right", "mouthPressRight"),
        ("Mouth_Smile_L", "mouthSmileLeft"),
        ("Mouth_Pucker_Up_L", "mouthPucker"),
        ("mouthOpen", "jawOpen"),
    ]:
        assert np.abs(got[key] - col(arkit)).max() < 1e-4, key

    jaw = got["jawOpen"]
    seal = np.maximum(got["mouthClose"], 0.5 * (got["MouthPressLeft"] + got["mouth_press_right"]))
    vowels, closures = _segments(OPEN_VOWELS, T), _segments(CLOSURES, T)
    assert len(vowels) >= 3 and len(closures) >= 3

    def peak(x, segs):
        return np.array([x[list(s)].max() for s in segs])

    # the mouth opens at the open vowels, and the lips seal at every m/b/p
    assert peak(jaw, vowels).max() > 0.5 and np.median(peak(jaw, vowels)) > 0.35, peak(jaw, vowels)
    assert peak(seal, closures).min() > 0.3, peak(seal, closures)
    assert peak(seal, closures).mean() > 2 * peak(seal, vowels).mean(), (peak(seal, closures), peak(seal, vowels))


@pytest.mark.slow
def test_blender_keys_through_the_service_and_reports_its_errors(tmp_path, server):
    from support.service import KEY_A

    ref = _cli_doc(tmp_path)
    audio = str(DEV / f"{CLIP}.wav")
    ok, bad_profile, bad_key, visemes = _run_blender(
        tmp_path,
        [
            {"service_url": server, "api_key": KEY_A, "audio": audio, "frame_start": 10},
            {"service_url": server, "api_key": KEY_A, "audio": audio, "profile": "nope"},
            {"service_url": server, "api_key": "wrong", "audio": audio},
            {
                "service_url": server,
                "api_key": KEY_A,
                "audio": audio,
                "keys": ["Basis", "viseme_PP", "viseme_aa", "Fcl_EYE_Close_L"],
            },
        ],
    )
    assert ok["error"] is None, ok["error"]
    T = ref["frame_count"]
    # the scene started at frame 10: the animation starts there and the range is the clip's
    assert ok["report"]["start"] == 10 and (ok["frame_start"], ok["frame_end"]) == (10, 10 + T - 1)
    assert ok["fps"] == 30 and ok["report"]["frames"] == T
    jaw = np.array(ok["values"]["jawOpen"])
    assert np.abs(jaw - np.array(ref["frames"])[:, ref["names"].index("jawOpen")]).max() < 1e-3
    assert "HTTP 404 Unknown profile: unknown profile 'nope'" in bad_profile["error"]
    assert "HTTP 401" in bad_key["error"]
    # a rig with only visemes: they are keyed from format=visemes, one value per frame, summing to 1 with sil
    assert visemes["error"] is None, visemes["error"]
    keyed = {"viseme_PP": "visemes", "viseme_aa": "visemes", "Fcl_EYE_Close_L": "vroid"}
    assert visemes["report"]["keyed"] == keyed
    pp, aa = np.array(visemes["values"]["viseme_PP"]), np.array(visemes["values"]["viseme_aa"])
    assert len(pp) == T and pp.max() > 0.3 and aa.max() > 0.3
    frames_of = lambda phones: [f for s in _segments(phones, T) for f in s]  # noqa: E731
    assert np.median(pp[frames_of(CLOSURES)]) > np.median(pp[frames_of(OPEN_VOWELS)])


@pytest.mark.slow
def test_the_zip_is_a_valid_blender_extension(tmp_path):
    """Blender 4.2's own extension checker (blender_ext.py validate) accepts the manifest and the zip."""
    spec = importlib.util.find_spec("bpy")
    if spec is None:
        pytest.fail("bpy is not installed: `make bpy` installs Blender 4.2 as a Python module (make test does)")
    cli = next(Path(spec.origin).parent.glob("4.*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    p = subprocess.run(
        [sys.executable, str(cli), "validate", str(_zip_addon(tmp_path))], capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 0 and "Success" in p.stdout, p.stdout + p.stderr


# ---------------------------------------------------------------- the Blender side (run as a script)


def _blender_main(spec_path: str, out_path: str) -> None:
    import bpy

    addon_utils = importlib.import_module("addon_utils")  # Blender's own module, there once bpy is

    spec = json.loads(Path(spec_path).read_text())
    bpy.ops.preferences.addon_install(filepath=spec["zip"], overwrite=True)
    installed = (Path(bpy.utils.user_resource("SCRIPTS", path="addons")) / "imitator_blender" / "__init__.py").exists()
    results = []
    for run in spec["runs"]:
        bpy.ops.wm.read_factory_settings(use_empty=True)  # a fresh scene (24 fps) for each run
        addon_utils.enable("imitator_blender", default_set=True)
        context = bpy.context
        p = context.preferences.addons["imitator_blender"].preferences
        p.service_url, p.api_key, p.cli = run.get("service_url", ""), run.get("api_key", ""), run.get("cli", "imitator")
        bpy.ops.mesh.primitive_uv_sphere_add()
        obj = context.active_object
        obj.shape_key_add(name="Basis")
        keys = [k for k in run.get("keys", ["Basis", *SHAPE_KEYS]) if k != "Basis"]
        for k in keys:
            obj.shape_key_add(name=k, from_mix=False)
        s = context.scene.imitator
        s.profile = run.get("profile", "")
        s.audio_path = run["audio"]
        context.scene.frame_start = run.get("frame_start", 1)
        row = {
            "addon_installed_from_zip": installed,
            "panel_registered": hasattr(bpy.types, "IMITATOR_PT_panel"),
            "audaspace": bpy.app.build_options.audaspace,
            "error": None,
        }
        try:
            assert bpy.ops.imitator.animate() == {"FINISHED"}
        except RuntimeError as e:  # an ERROR report: the operator was cancelled
            row["error"] = str(e)
            results.append(row)
            continue
        scene = context.scene
        report = json.loads(json.dumps(scene["imitator_last_report"].to_dict()))
        action = obj.data.shape_keys.animation_data.action
        curves = {fc.data_path.split('"')[1]: fc for fc in action.fcurves}
        frames = range(report["start"], report["end"] + 1)
        row.update(
            fps=scene.render.fps,
            fps_base=scene.render.fps_base,
            frame_start=scene.frame_start,
            frame_end=scene.frame_end,
            report=report,
            keyframes={k: len(fc.keyframe_points) for k, fc in curves.items()},
            interpolation=sorted({kp.interpolation for fc in curves.values() for kp in fc.keyframe_points}),
            values={k: [fc.evaluate(f) for f in frames] for k, fc in curves.items()},
            sound_strips=[Path(st.sound.filepath).name for st in scene.sequence_editor.sequences if st.type == "SOUND"]
            if scene.sequence_editor
            else [],
        )
        results.append(row)
    Path(out_path).write_text(json.dumps(results))


if __name__ == "__main__":
    _blender_main(sys.argv[1], sys.argv[2])
