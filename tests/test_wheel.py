"""A wheel built from the repository works outside the checkout: one installed name (`imitator`), the
shipped model found through importlib.resources, and `imitator animate` writes a GLB from it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from support.service import speech_like, wav_bytes

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dist")
    r = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(REPO)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = out.glob("imitator-*.whl")
    return whl


def test_wheel_installs_one_name(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"imitator"}, top
    for must in (
        "imitator/model/imitator.py",
        "imitator/service/app.py",
        "imitator/export/model.py",
        "imitator/runtime/animator.py",
        "imitator/assets/default_model/export/metadata.json",
        "imitator/assets/topology_mediapipe.npz",
        "imitator/service/web/index.html",
        "imitator/cli/__init__.py",
        "imitator/enrolment/pipeline.py",
        "imitator/shipping/ship.py",
    ):
        assert must in names, must
    # the frozen Whisper encoder (made at set-up, not in git): its graphs and their one shared weights file, so the
    # installed model animates (test_wheel_animates_outside_the_checkout)
    from imitator.export.whisper import WHISPER_FILES

    for name in WHISPER_FILES:
        assert f"imitator/assets/default_model/export/{name}" in names, name
    assert not any(n.startswith(("imitator/benchmarks", "benchmarks/", "harness/", "tests/")) for n in names)


def test_wheel_animates_outside_the_checkout(wheel, tmp_path):
    # no PYTHONPATH: the checkout must not be visible (pip would even take its egg-info for an install)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH" and not k.startswith("IMITATOR_")}
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120, env=env)
    py = venv / "bin" / "python"
    r = subprocess.run(
        [str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    # The dependencies come from this environment's site-packages (no download); the project itself only
    # from the wheel: this environment's editable-install hook is not processed from a plain path entry.
    fresh_site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
        env=env,
    ).stdout.strip()
    Path(fresh_site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    work = tmp_path / "elsewhere"
    work.mkdir()
    (work / "speech.wav").write_bytes(wav_bytes(speech_like(2.0)))
    where = subprocess.run(
        [
            str(py),
            "-c",
            "import json, imitator, imitator.assets as a, imitator.model as m; "
            "print(json.dumps([imitator.__file__, str(a.default_model_dir()), m.__file__]))",
        ],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert where.returncode == 0, where.stderr
    for path in json.loads(where.stdout):
        assert path.startswith(fresh_site) and not path.startswith(str(REPO)), path
    r = subprocess.run(
        [str(venv / "bin" / "imitator"), "animate", "speech.wav", "--out", "speech.glb"],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    glb = (work / "speech.glb").read_bytes()
    assert glb[:4] == b"glTF" and len(glb) > 10_000
    assert "60 frames" in r.stdout, r.stdout
