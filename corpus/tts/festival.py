"""festival 2.5 voices (kal_diphone, cmu_us_slt_arctic_hts) through a Scheme script.

One ``festival --batch`` process per synthesis runs ``SynthText``, ``utt.save.wave`` and prints the
Segment relation (name, end).  The text reaches Scheme through an environment variable; ``getenv``
returns a symbol, so it is wrapped with ``format``.  Phones are in the ``radio`` phone set (both voices
select it) and are mapped with :mod:`corpus.phones`.  Segment i spans [end_{i-1}, end_i); the last segment
(a pause) is stretched to the end of the audio.

Timing sources: for kal_diphone the Segment ends are the target durations that the diphone (residual
LPC) synthesiser imposes on the waveform; for the HTS voice the C module writes the durations that the
HMM duration model actually generated (5 ms frames) back into the Segment relation, so they match the audio.
Festival's segments are whole phones: a stop's segment starts at its closure (the diphone/HMM boundaries
sit at the closure onset), so no correction is applied -- unlike espeak-ng.

Rate: kal_diphone via ``Duration_Stretch`` = 1.1 (the voice's own default) / rate; the HTS voice ignores
Duration_Stretch, so its hts_engine ``-r`` (speech speed) parameter = rate is used.
Pitch: kal_diphone via its linear-regression intonation targets (``int_lr_params`` target_f0_mean and
target_f0_std scaled by 2**(pitch/12)).  The festival build's HTS module only accepts ``-m`` and ``-r``
(no half-tone shift), so for cmu_us_slt_arctic_hts ``pitch_applied`` is False and
:func:`corpus.tts.synthesize.synthesize` applies its timing-preserving DSP pitch shift.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import soundfile as sf

from imitator.corpus.phones import to_arpabet
from imitator.corpus.tts.voice import RawSynthesis, TTSError, Voice, intervals_from_ends

VOICES = ("kal_diphone", "cmu_us_slt_arctic_hts")
TIMEOUT_S = 60.0
_KAL_STRETCH = 1.1
_KAL_F0 = (105.0, 14.0)

_SCRIPT_HEAD = """
(define (env name) (format nil "%s" (getenv name)))
(set! imi_text (env "IMITATOR_TEXT"))
(set! imi_wav (env "IMITATOR_WAV"))
"""
_SCRIPT_TAIL = """
(set! utt (SynthText imi_text))
(utt.save.wave utt imi_wav 'riff)
(mapcar (lambda (s) (format t "IMISEG %s %f\\n" (item.name s) (item.feat s "end")))
        (utt.relation.items utt 'Segment))
(format t "IMIDONE\\n")
"""


def _voice_setup(voice: Voice) -> str:
    if voice.name == "kal_diphone":
        k = 2.0 ** (voice.pitch / 12.0)
        return (
            f"(voice_kal_diphone)\n"
            f"(Parameter.set 'Duration_Stretch {_KAL_STRETCH / voice.rate:.6f})\n"
            f"(set! int_lr_params '((target_f0_mean {_KAL_F0[0] * k:.3f}) (target_f0_std {_KAL_F0[1] * k:.3f})"
            f" (model_f0_mean 170) (model_f0_std 34)))\n"
        )
    if voice.name == "cmu_us_slt_arctic_hts":
        return (
            "(voice_cmu_us_slt_arctic_hts)\n"
            "(set! hts_engine_params (append cmu_us_slt_arctic_hts::hts_engine_params "
            f'(list (list "-r" {voice.rate:.6f}))))\n'
        )
    raise TTSError(f"festival: unknown voice {voice.name!r}; known: {VOICES}")


def synth(text: str, voice: Voice) -> RawSynthesis:
    if shutil.which("festival") is None:
        raise TTSError("festival: the festival binary is not installed")
    tmp = Path(tempfile.mkdtemp(prefix="imitator-festival-"))
    try:
        script = tmp / "synth.scm"
        wav = tmp / "out.wav"
        script.write_text(_SCRIPT_HEAD + _voice_setup(voice) + _SCRIPT_TAIL)
        env = dict(os.environ, IMITATOR_TEXT=" ".join(text.split()), IMITATOR_WAV=str(wav))
        try:
            proc = subprocess.run(
                ["festival", "--batch", str(script)],
                capture_output=True,
                env=env,
                cwd=tmp,
                timeout=TIMEOUT_S,
                check=False,
            )
        except subprocess.TimeoutExpired as e:
            raise TTSError(f"festival: synthesis timed out after {TIMEOUT_S:.0f} s (voice {voice.name})") from e
        out = proc.stdout.decode(errors="replace")
        if proc.returncode != 0 or "IMIDONE" not in out or not wav.exists():
            raise TTSError(
                f"festival: synthesis failed (voice {voice.name}, rc {proc.returncode}): "
                f"{proc.stderr.decode(errors='replace').strip()[-500:]}"
            )
        audio, sr = sf.read(wav, dtype="float32", always_2d=False)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if audio.ndim > 1:
        audio = audio.mean(axis=1)
    names, ends = [], []
    for line in out.splitlines():
        if line.startswith("IMISEG "):
            _, name, end = line.split()
            names.append(to_arpabet(name, "radio"))
            ends.append(float(end))
    if not names or audio.size == 0:
        raise TTSError(f"festival: no segments/audio for {text!r} (voice {voice.name})")
    phones, times = intervals_from_ends(names, ends, len(audio) / sr)
    return RawSynthesis(
        audio=audio.astype(np.float32),
        sample_rate=int(sr),
        phones=phones,
        phone_times=times,
        pitch_applied=(voice.name == "kal_diphone" or voice.pitch == 0.0),
    )


def voices() -> list[str]:
    roots = [Path("/usr/share/festival/voices")]
    have = {p.name for r in roots if r.exists() for p in r.glob("*/*") if p.is_dir()}
    return [v for v in VOICES if v in have]
