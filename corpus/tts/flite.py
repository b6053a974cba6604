"""flite 2.2 voices (kal, kal16, awb, rms, slt) with phone end times from ``-psdur``.

``flite -voice X -psdur -t TEXT -o out.wav`` prints ``phone:end`` pairs (flite's ``cmu`` phone set, the
same inventory as festival's radio set).  Phone i spans [end_{i-1}, end_i); the last phone is stretched
to the end of the audio.  Like festival, flite's segments are whole phones, so a stop's segment already
starts at its closure; no correction is applied.

Rate: ``--setf duration_stretch=`` default/rate (the defaults, 1.1 for kal/kal16 and 1.0 for the others,
were found by checking which value reproduces the default waveform bit for bit).
Pitch: ``--setf int_f0_target_mean=`` default * 2**(pitch/12) for kal/kal16 (default 95 Hz), awb (132 Hz)
and slt (172 Hz) -- defaults found the same way.  rms ignores the f0 target (its output is unchanged), so
for rms ``pitch_applied`` is False and :func:`corpus.tts.synthesize.synthesize` applies its DSP pitch shift.
kal is an 8 kHz voice (upsampled to 16 kHz downstream, so it has no energy above 4 kHz).
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import soundfile as sf

from imitator.corpus.phones import to_arpabet
from imitator.corpus.tts.voice import RawSynthesis, TTSError, Voice, intervals_from_ends

VOICES = ("kal", "kal16", "awb", "rms", "slt")
DEFAULT_STRETCH = {"kal": 1.1, "kal16": 1.1, "awb": 1.0, "rms": 1.0, "slt": 1.0}
DEFAULT_F0_MEAN = {"kal": 95.0, "kal16": 95.0, "awb": 132.0, "slt": 172.0}  # rms: no f0 control
TIMEOUT_S = 30.0


def synth(text: str, voice: Voice) -> RawSynthesis:
    if voice.name not in VOICES:
        raise TTSError(f"flite: unknown voice {voice.name!r}; known: {VOICES}")
    if shutil.which("flite") is None:
        raise TTSError("flite: the flite binary is not installed")
    text = " ".join(text.split())
    tmp = Path(tempfile.mkdtemp(prefix="imitator-flite-"))
    try:
        wav = tmp / "out.wav"
        cmd = [
            "flite",
            "-voice",
            voice.name,
            "--setf",
            f"duration_stretch={DEFAULT_STRETCH[voice.name] / voice.rate:.6f}",
        ]
        pitch_applied = voice.pitch == 0.0
        if voice.pitch != 0.0 and voice.name in DEFAULT_F0_MEAN:
            cmd += ["--setf", f"int_f0_target_mean={DEFAULT_F0_MEAN[voice.name] * 2.0 ** (voice.pitch / 12.0):.4f}"]
            pitch_applied = True
        cmd += ["-psdur", "-t", text, "-o", str(wav)]
        try:
            proc = subprocess.run(cmd, capture_output=True, timeout=TIMEOUT_S, check=False, cwd=tmp)
        except subprocess.TimeoutExpired as e:
            raise TTSError(f"flite: synthesis timed out after {TIMEOUT_S:.0f} s (voice {voice.name})") from e
        if proc.returncode != 0 or not wav.exists():
            raise TTSError(
                f"flite: synthesis failed (voice {voice.name}, rc {proc.returncode}): "
                f"{proc.stderr.decode(errors='replace').strip()[-500:]}"
            )
        audio, sr = sf.read(wav, dtype="float32", always_2d=False)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    names, ends = [], []
    for tok in proc.stdout.decode(errors="replace").split():
        if ":" not in tok:
            continue
        name, _, end = tok.rpartition(":")
        try:
            e = float(end)
        except ValueError:
            continue
        names.append(to_arpabet(name, "cmu"))
        ends.append(e)
    if not names or audio.size == 0:
        raise TTSError(f"flite: no phones/audio for {text!r} (voice {voice.name})")
    phones, times = intervals_from_ends(names, ends, len(audio) / sr)
    return RawSynthesis(
        audio=np.asarray(audio, np.float32),
        sample_rate=int(sr),
        phones=phones,
        phone_times=times,
        pitch_applied=pitch_applied,
    )


def voices() -> list[str]:
    if shutil.which("flite") is None:
        return []
    try:
        out = subprocess.run(["flite", "-lv"], capture_output=True, timeout=10).stdout.decode()
    except (subprocess.TimeoutExpired, OSError):
        return []
    have = set(out.replace("Voices available:", "").split())
    return [v for v in VOICES if v in have]
