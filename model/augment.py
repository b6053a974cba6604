"""Audio augmentation: what carries transfer from synthesised training speech to real voices
through real microphones (see reference-facts section 5: +11 points frame accuracy, +17 points
bilabial recall from this kind of augmentation).

Waveform level (numpy, per training example, `augment_example`):
  * speed 0.9-1.1 (tempo + pitch, like tape speed) with the motion, lip weights and phone
    labels resampled to the new duration, so audio and motion stay aligned;
  * synthetic reverb (exponentially decaying noise impulse response, RT60 0.1-0.6 s);
  * band limiting (Butterworth low-pass 3-7.5 kHz, high-pass 60-400 Hz: phone / laptop mics);
  * coloured noise (white / pink / brown) at 10-30 dB SNR;
  * gain -12..+6 dB (with clipping at full scale).
Spectrogram level (torch, inside MelEncoder during training, `SpecAugment`):
  * VTLP-style vocal-tract-length / formant warp: the mel axis is rescaled by 0.9-1.1;
  * frequency masking (up to 2 bands of up to 8 mel bins).
Channel level (numpy + PyAV, `channel_augment`, opt-in through `AugmentConfig.channel`): what a
real recording chain does to a voice, every step time-aligned to the input so phone timings stay
valid:
  * room reverb with a direct path, early reflections and a decaying diffuse tail (RT60 0.15-0.8 s);
  * white / pink / brown / babble / mains-hum noise at 5-30 dB SNR;
  * microphone colouration (gentle random EQ), gain -18..+6 dB with clipping;
  * telephone band (300-3400 Hz through 8 kHz, mu-law / A-law);
  * lossy codec round trips (MP3, AAC, Opus at low bitrates) with the encoder delay removed.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from math import gcd

import numpy as np
import torch
from scipy import signal

from imitator.constants import FPS, SAMPLE_RATE


@dataclass
class ChannelConfig:
    """Probabilities and ranges for `channel_augment`. The defaults follow what real test audio
    looks like rather than what is easy: about half of it has been through a lossy codec, a few
    clips are phone calls, rooms and background noise are common, and the recording level is never
    the synthesiser's. Bitrates are a few discrete values per codec because each (codec, bitrate)
    has its delay measured once and cached (`codec_delay`)."""

    p_codec: float = 0.5
    codec_kbps: dict[str, tuple[int, ...]] = field(
        default_factory=lambda: {"mp3": (16, 24, 32, 40, 48), "aac": (16, 24, 32, 48), "opus": (8, 12, 16, 24, 32)}
    )
    p_telephone: float = 0.1
    p_reverb: float = 0.35
    rt60: tuple[float, float] = (0.15, 0.8)
    drr_db: tuple[float, float] = (-3.0, 12.0)
    p_noise: float = 0.6
    noise_kinds: tuple[str, ...] = ("white", "pink", "brown", "babble", "hum")  # babble needs a pool
    snr_db: tuple[float, float] = (5.0, 30.0)
    p_eq: float = 0.4
    eq_db: float = 6.0
    gain_db: tuple[float, float] = (-18.0, 6.0)
    # stages only the "wide" preset turns on (0 leaves the default chain's random draws as they were)
    p_device: float = 0.0  # a small built-in microphone with random capsule, port and DSP band
    p_narrowband: float = 0.0  # linear PCM at a low sample rate (VoIP leg, voice recorder)
    narrowband_rates: tuple[int, ...] = (8000, 11025, 12000)


CHANNEL_PRESETS = ("default", "wide")


def channel_preset(name: str) -> ChannelConfig:
    """A named recording-chain recipe (`imitator features --channel`, `TrainConfig.feature_channel`).
    "wide" adds more and longer rooms, lower SNRs, small-device microphones and narrowband carriage:
    the channels real-speech closure recall was weakest on. Its stages are randomised; they are not the
    fixed benchmark channels (`laptop_microphone`, `narrowband` at 8 kHz)."""
    if name == "default":
        return ChannelConfig()
    if name == "wide":
        return ChannelConfig(p_reverb=0.5, rt60=(0.15, 1.0), snr_db=(3.0, 30.0), p_device=0.25, p_narrowband=0.1)
    raise ValueError(f"unknown channel preset {name!r}: one of {', '.join(CHANNEL_PRESETS)}")


@dataclass
class AugmentConfig:
    p_speed: float = 0.5
    speed_range: tuple[float, float] = (0.9, 1.1)
    p_reverb: float = 0.3
    p_band: float = 0.3
    p_noise: float = 0.5
    snr_db: tuple[float, float] = (10.0, 30.0)
    p_gain: float = 0.5
    p_vtlp: float = 0.5
    vtlp_range: tuple[float, float] = (0.9, 1.1)
    p_freq_mask: float = 0.5
    freq_mask_bins: int = 8
    # None keeps the original waveform chain above; a ChannelConfig replaces it by `channel_augment`.
    channel: ChannelConfig | None = None


def resample_time(x: np.ndarray, new_len: int) -> np.ndarray:
    """Linear resampling of axis 0 to new_len samples (endpoints aligned)."""
    n = x.shape[0]
    if new_len == n:
        return x
    pos = np.linspace(0, n - 1, new_len)
    i0 = np.floor(pos).astype(int)
    i1 = np.minimum(i0 + 1, n - 1)
    w = (pos - i0).reshape(-1, *([1] * (x.ndim - 1)))
    return (x[i0] * (1 - w) + x[i1] * w).astype(x.dtype)


def coloured_noise(n: int, beta: float, rng: np.random.Generator) -> np.ndarray:
    """Noise with power spectrum ~ 1/f^beta (0 white, 1 pink, 2 brown), unit RMS."""
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n)
    f[0] = f[1] if n > 1 else 1.0
    x = np.fft.irfft(spec / f ** (beta / 2), n)
    return (x / (np.sqrt(np.mean(x**2)) + 1e-12)).astype(np.float32)


def add_noise(audio: np.ndarray, snr_db: float, beta: float, rng) -> np.ndarray:
    p = np.mean(audio**2) + 1e-10
    return audio + coloured_noise(len(audio), beta, rng) * np.sqrt(p / 10 ** (snr_db / 10))


def reverb(audio: np.ndarray, rt60: float, wet: float, rng, sr: int = SAMPLE_RATE) -> np.ndarray:
    n = max(int(rt60 * sr), 16)
    t = np.arange(n) / sr
    ir = rng.standard_normal(n) * np.exp(-6.9 * t / rt60)
    ir[0] = 0.0
    ir = ir / (np.sqrt(np.sum(ir**2)) + 1e-12)
    rev = signal.fftconvolve(audio, ir)[: len(audio)]
    out = (1 - wet) * audio + wet * rev
    peak = np.max(np.abs(audio)) + 1e-9
    return (out * peak / (np.max(np.abs(out)) + 1e-9)).astype(np.float32)


def band_limit(audio: np.ndarray, low_cut: float | None, high_cut: float | None, sr: int = SAMPLE_RATE) -> np.ndarray:
    out = audio
    if high_cut is not None:
        out = signal.sosfilt(signal.butter(6, high_cut, "lowpass", fs=sr, output="sos"), out)
    if low_cut is not None:
        out = signal.sosfilt(signal.butter(2, low_cut, "highpass", fs=sr, output="sos"), out)
    return out.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Channel augmentation. Every step returns the input length with the speech where it was: the
# phone and motion labels are per video frame, so a step that shifted the audio by even a few
# milliseconds would teach the model the wrong timing. Filters are therefore zero-phase, the room
# impulse response starts with its direct path at lag 0, and codec round trips have their
# encoder/decoder delay measured and removed.
# ---------------------------------------------------------------------------------------------


def _resample(x: np.ndarray, sr_in: int, sr_out: int) -> np.ndarray:
    """Polyphase resampling; its FIR is linear-phase and centred, so it adds no delay."""
    if sr_in == sr_out or len(x) == 0:
        return np.asarray(x, np.float32)
    g = gcd(int(sr_in), int(sr_out))
    return signal.resample_poly(x, sr_out // g, sr_in // g).astype(np.float32)


def _fit_length(x: np.ndarray, n: int) -> np.ndarray:
    x = x[:n]
    return np.pad(x, (0, n - len(x))) if len(x) < n else x


def _zero_phase(sos: np.ndarray, x: np.ndarray) -> np.ndarray:
    """sosfiltfilt that also copes with clips shorter than its default edge padding."""
    if len(x) < 2:
        return np.asarray(x, np.float32).copy()
    padlen = min(3 * (2 * len(sos) + 1), len(x) - 1)
    return signal.sosfiltfilt(sos, x, padlen=padlen).astype(np.float32)


# --- lossy codecs (PyAV) ---------------------------------------------------------------------

# FFmpeg encoder and decoder for each codec. mp3float rather than mp3: same decoder, float output.
_CODECS = {"mp3": ("libmp3lame", "mp3float"), "aac": ("aac", "aac"), "opus": ("libopus", "opus")}


@functools.cache
def available_codecs() -> tuple[str, ...]:
    """The codecs of `_CODECS` this PyAV build can both encode and decode (wheels differ; the
    av 18 wheel has all three)."""
    from av.codec.codec import Codec, UnknownCodecError

    found = []
    for name, (enc, dec) in _CODECS.items():
        try:
            Codec(enc, "w"), Codec(dec, "r")
        except UnknownCodecError:
            continue
        found.append(name)
    return tuple(found)


def _frame_to_float(frame) -> np.ndarray:
    a = frame.to_ndarray().reshape(-1)
    if np.issubdtype(a.dtype, np.integer):
        return (a / float(np.iinfo(a.dtype).max + 1)).astype(np.float32)
    return a.astype(np.float32)


def _encode_decode(audio: np.ndarray, codec: str, kbps: float, sr: int) -> np.ndarray:
    """One encode + decode in memory, no container (a container would only add muxing cost and
    its own, format-dependent handling of the priming samples). Returns the decoded signal at sr,
    still delayed by the codec."""
    import av

    enc_name, dec_name = _CODECS[codec]
    enc = av.CodecContext.create(enc_name, "w")
    rates = enc.codec.audio_rates or (sr,)
    rate = sr if sr in rates else min((r for r in rates if r >= sr), default=max(rates))
    formats = [f.name for f in enc.codec.audio_formats]
    enc.sample_rate, enc.layout, enc.bit_rate = rate, "mono", int(round(kbps * 1000))
    enc.format = "fltp" if "fltp" in formats else "flt" if "flt" in formats else formats[0]
    enc.time_base = Fraction(1, rate)
    enc.open()
    # One frame for the whole clip: PyAV re-chunks it to the encoder's frame size (and format).
    frame = av.AudioFrame.from_ndarray(_resample(audio, sr, rate)[None, :], format="fltp", layout="mono")
    frame.sample_rate, frame.pts, frame.time_base = rate, 0, enc.time_base
    packets = enc.encode(frame) + enc.encode(None)

    dec = av.CodecContext.create(dec_name, "r")
    dec.sample_rate, dec.layout = rate, "mono"
    if enc.extradata:  # AAC's AudioSpecificConfig, Opus's OpusHead
        dec.extradata = enc.extradata
    chunks, out_rate = [], rate
    for packet in packets + [None]:
        for f in dec.decode(packet):
            chunks.append(_frame_to_float(f))
            out_rate = f.sample_rate  # the Opus decoder always gives 48 kHz
    y = np.concatenate(chunks) if chunks else np.zeros(0, np.float32)
    return _resample(y, out_rate, sr)


def _delay_probe(sr: int) -> np.ndarray:
    """0.5 s of speech-band noise with irregularly spaced clicks: a sharp, unambiguous
    cross-correlation peak that survives every codec at its lowest bitrate."""
    rng = np.random.default_rng(1234)
    n = sr // 2
    x = (
        signal.sosfilt(signal.butter(4, min(3000.0, 0.4 * sr), "lowpass", fs=sr, output="sos"), rng.standard_normal(n))
        * 0.1
    )
    x[(np.array([0.05, 0.13, 0.19, 0.31, 0.37, 0.44]) * n).astype(int)] += 0.6
    return x.astype(np.float32)


@functools.cache
def codec_delay(codec: str, kbps: float, sr: int = SAMPLE_RATE) -> int:
    """Samples (at sr) by which a round trip through `codec` at `kbps` delays the signal.

    Measured rather than looked up: FFmpeg's decoders drop the priming samples for some codecs
    (LAME's 1105, Opus pre-skip) but not others (the AAC encoder's 1024), packet timestamps do not
    say which, and Opus's delay moves by a couple of samples at its narrowband bitrates. The probe
    runs once per (codec, bitrate, rate); the delay is a property of the codec configuration, not
    of the content, so it holds for every clip."""
    probe = _delay_probe(sr)
    y = _encode_decode(probe, codec, kbps, sr)
    cc = signal.correlate(y, probe, mode="full", method="fft")
    return int(np.argmax(cc)) - (len(probe) - 1)


def codec_round_trip(audio: np.ndarray, codec: str, bitrate: float, sr: int = SAMPLE_RATE) -> np.ndarray:
    """Encode mono float audio with `codec` ("mp3", "aac" or "opus"; see `available_codecs`) at
    `bitrate` kbit/s and decode it again: the band limit, pre-echo, spectral holes and noise
    substitution of low-bitrate speech codecs, as in uploaded and messaging-app audio. The result
    has the input's length and timing (codec delay removed, see `codec_delay`), float32 at sr.
    Raises ValueError for an unknown codec or a bitrate given in bit/s, av.FFmpegError if the
    encoder refuses the input."""
    if codec not in _CODECS:
        raise ValueError(f"unknown codec {codec!r}; expected one of {sorted(_CODECS)}")
    if not 1 <= bitrate <= 512:
        raise ValueError(f"bitrate is in kbit/s (1-512), got {bitrate}")
    x = np.clip(np.asarray(audio, np.float32).reshape(-1), -1.0, 1.0)
    if len(x) == 0:
        return x.copy()
    d = codec_delay(codec, bitrate, sr)
    y = _encode_decode(x, codec, bitrate, sr)
    y = np.concatenate([np.zeros(-d, np.float32), y]) if d < 0 else y[d:]
    return _fit_length(y, len(x)).astype(np.float32)


# --- telephone -------------------------------------------------------------------------------

_MU, _A = 255.0, 87.6


def compand_quantise(x: np.ndarray, law: str = "mu", bits: int = 8) -> np.ndarray:
    """G.711-style 8-bit companding: compress with the continuous mu-law (North America, Japan) or
    A-law (elsewhere), quantise uniformly, expand. Quiet speech keeps its precision and loud speech
    gets coarse steps, the telephone's characteristic level-dependent noise. (G.711 itself uses a
    segmented approximation of these curves; the difference is a fraction of a dB.)"""
    x = np.clip(np.asarray(x, np.float64), -1.0, 1.0)
    a = np.abs(x)
    if law == "mu":
        y = np.log1p(_MU * a) / np.log1p(_MU)
    elif law == "a":
        k = 1.0 + np.log(_A)
        y = np.where(a < 1 / _A, _A * a / k, (1.0 + np.log(np.maximum(_A * a, 1.0))) / k)
    else:
        raise ValueError(f"law must be 'mu' or 'a', got {law!r}")
    steps = 2 ** (bits - 1) - 1
    y = np.round(y * steps) / steps
    if law == "mu":
        a = np.expm1(y * np.log1p(_MU)) / _MU
    else:
        a = np.where(y < 1 / k, y * k / _A, np.exp(y * k - 1.0) / _A)
    return (np.sign(x) * a).astype(np.float32)


@functools.cache
def _telephone_filter(sr: int, low: float, high: float) -> np.ndarray:
    """The voice band with a steep top edge like a G.712 channel filter (elliptic, about 60 dB down
    at 4 kHz once run forward and backward) so little is left near 4 kHz for the 8 kHz resampler
    to alias, and a gentle second-order bottom edge."""
    top = signal.ellip(6, 0.2, 60, min(high, 0.42 * sr), "lowpass", fs=sr, output="sos")
    return np.concatenate([top, signal.butter(2, low, "highpass", fs=sr, output="sos")])


def telephone(
    audio: np.ndarray, sr: int = SAMPLE_RATE, law: str | None = "mu", band: tuple[float, float] = (300.0, 3400.0)
) -> np.ndarray:
    """A narrowband phone call: the 300-3400 Hz voice band, the signal carried at 8 kHz, optional
    8-bit mu-law / A-law companding, and back to sr; the band filter runs at both ends, as the
    send and receive filters of a real line do (the second one also removes the resampler's
    images). Nothing above 4 kHz survives, which takes away most of the fricative and burst cues
    the model may otherwise lean on."""
    x = np.asarray(audio, np.float32).reshape(-1)
    n = len(x)
    if n == 0:
        return x.copy()
    sos = _telephone_filter(sr, band[0], band[1])
    nb = _resample(_zero_phase(sos, x), sr, 8000)  # send filter, 8 kHz line
    if law is not None:
        nb = compand_quantise(nb, law)
    return _zero_phase(sos, _fit_length(_resample(nb, 8000, sr), n))  # receive filter


def narrowband(audio: np.ndarray, sr: int = SAMPLE_RATE, rate: int = 8000) -> np.ndarray:
    """The signal carried at `rate` (8 kHz) as 16-bit linear PCM and back to sr: nothing above rate/2 survives
    (the resampler's own anti-alias filter), but unlike `telephone` the low band is kept and nothing is
    companded, as a narrowband VoIP leg or an old voice recorder gives."""
    x = np.asarray(audio, np.float32).reshape(-1)
    if len(x) == 0:
        return x.copy()
    nb = np.round(np.clip(_resample(x, sr, rate), -1.0, 1.0) * 32767.0) / 32767.0
    return _fit_length(_resample(nb.astype(np.float32), rate, sr), len(x))


# --- room ------------------------------------------------------------------------------------


def room_impulse_response(rt60: float, drr_db: float, rng: np.random.Generator, sr: int = SAMPLE_RATE) -> np.ndarray:
    """A plausible small-room impulse response: the direct path (1 at lag 0, so the reverberant
    speech stays aligned with its labels), 3-8 discrete early reflections 5-50 ms later (desk,
    walls, ceiling), and a diffuse tail of noise that builds up over the first tens of ms and
    decays 60 dB in rt60 seconds, faster above ~2 kHz as in real rooms (air and soft-surface
    absorption). Early + tail energy is scaled to the direct-to-reverberant ratio drr_db (low for
    a distant laptop, high for a headset); no reflection is allowed to be louder than the direct
    path."""
    n = max(int(rt60 * sr), int(0.06 * sr))
    t = np.arange(n) / sr
    noise = rng.standard_normal(n)
    pole = np.exp(-2 * np.pi * rng.uniform(1500.0, 3000.0) / sr)
    low = signal.lfilter([1 - pole], [1, -pole], noise)
    tail = low * np.exp(-6.9 * t / rt60) + (noise - low) * np.exp(-6.9 * t / (rt60 * rng.uniform(0.4, 0.8)))
    onset, build_up = rng.uniform(0.005, 0.015), rng.uniform(0.01, 0.04)
    tail *= np.clip((t - onset) / build_up, 0.0, 1.0)

    early = np.zeros(n)
    k = int(rng.integers(3, 9))
    times = rng.uniform(0.005, 0.05, k)
    np.add.at(
        early,
        (times * sr).astype(int),
        rng.choice([-1.0, 1.0], k) * rng.uniform(0.3, 1.0, k) * np.exp(-6.9 * times / rt60),
    )

    reverberant = 10 ** (-drr_db / 10)  # energy, direct path = 1
    f_early = rng.uniform(0.2, 0.6)
    early *= np.sqrt(f_early * reverberant / (np.sum(early**2) + 1e-12))
    tail *= np.sqrt((1 - f_early) * reverberant / (np.sum(tail**2) + 1e-12))
    ir = np.clip(early, -0.8, 0.8) + tail
    ir[0] = 1.0
    return ir.astype(np.float32)


def room_reverb(
    audio: np.ndarray, rng: np.random.Generator, rt60: float, drr_db: float, sr: int = SAMPLE_RATE
) -> np.ndarray:
    """Convolve with `room_impulse_response`; the output keeps the input's length and peak (like
    `reverb`), so reverberation does not double as a gain change."""
    x = np.asarray(audio, np.float32).reshape(-1)
    if len(x) == 0:
        return x.copy()
    out = signal.oaconvolve(x, room_impulse_response(rt60, drr_db, rng, sr))[: len(x)]
    peak = np.max(np.abs(x))
    return (out * peak / (np.max(np.abs(out)) + 1e-9)).astype(np.float32)


# --- noise -----------------------------------------------------------------------------------


def babble_noise(
    n: int, pool: Sequence[np.ndarray], rng: np.random.Generator, talkers: tuple[int, int] = (3, 6)
) -> np.ndarray | None:
    """Cafe / office babble: 3-6 other utterances from `pool` (same sample rate), each started at
    a random point (wrapping round, so short ones repeat), at levels within +-3 dB of each other,
    summed. Unit RMS; None if the pool has nothing audible. The caller should leave the clip's own
    utterance out of the pool."""
    usable = [np.asarray(u, np.float64).reshape(-1) for u in pool]
    usable = [u for u in usable if len(u) and np.any(u)]
    if n == 0 or not usable:
        return None
    k = int(rng.integers(talkers[0], talkers[1] + 1))
    chosen = rng.choice(len(usable), size=k, replace=len(usable) < k)
    out = np.zeros(n)
    for i in chosen:
        u = usable[i]
        seg = u[(int(rng.integers(len(u))) + np.arange(n)) % len(u)]
        out += seg / np.sqrt(np.mean(u**2)) * 10 ** (rng.uniform(-3, 3) / 20)
    rms = np.sqrt(np.mean(out**2))
    return (out / rms).astype(np.float32) if rms > 1e-9 else None


def mains_hum(n: int, rng: np.random.Generator, sr: int = SAMPLE_RATE) -> np.ndarray:
    """Ground-loop hum: 50 or 60 Hz (slightly off nominal) with 3-12 harmonics of random, falling
    amplitudes and phases, the buzz of cheap interfaces and laptop chargers. Unit RMS."""
    f0 = float(rng.choice([50.0, 60.0])) * (1 + rng.uniform(-0.003, 0.003))
    k = np.arange(1, int(rng.integers(3, 13)) + 1)
    k = k[k * f0 < 0.45 * sr]
    amp = rng.uniform(0.2, 1.0, len(k)) / k ** rng.uniform(0.5, 1.5)
    amp[0] = 1.0
    phase = rng.uniform(0, 2 * np.pi, len(k))
    t = np.arange(n) / sr
    x = (amp[:, None] * np.sin(2 * np.pi * f0 * k[:, None] * t[None, :] + phase[:, None])).sum(0)
    return (x / (np.sqrt(np.mean(x**2)) + 1e-12)).astype(np.float32)


_BETA = {"white": 0.0, "pink": 1.0, "brown": 2.0}


def make_noise(
    kind: str, n: int, rng: np.random.Generator, sr: int = SAMPLE_RATE, babble_pool: Sequence[np.ndarray] | None = None
) -> np.ndarray:
    """Unit-RMS noise of `kind`: white, pink, brown, babble (pink if there is no usable pool) or hum."""
    if kind == "babble":
        b = babble_noise(n, babble_pool or (), rng)
        return b if b is not None else coloured_noise(n, 1.0, rng)
    if kind == "hum":
        return mains_hum(n, rng, sr)
    if kind in _BETA:
        return coloured_noise(n, _BETA[kind], rng)
    raise ValueError(f"unknown noise kind {kind!r}")


def mix_at_snr(audio: np.ndarray, noise: np.ndarray, snr_db: float) -> np.ndarray:
    """audio + noise scaled so that the clip's SNR (mean power over the whole clip) is exactly
    snr_db. A silent clip has no defined SNR and is returned unchanged."""
    x = np.asarray(audio, np.float32)
    ps, pn = float(np.mean(x.astype(np.float64) ** 2)), float(np.mean(np.asarray(noise, np.float64) ** 2))
    if len(x) == 0 or ps < 1e-12 or pn <= 0.0:
        return x.copy()
    return (x + noise * np.sqrt(ps / (pn * 10 ** (snr_db / 10)))).astype(np.float32)


# --- microphone and level --------------------------------------------------------------------


def _biquad(kind: str, f0: float, gain_db: float, q: float, sr: int) -> np.ndarray:
    """RBJ audio-EQ-cookbook peaking / shelf biquad as one sos row."""
    A, w = 10 ** (gain_db / 40), 2 * np.pi * f0 / sr
    alpha, c = np.sin(w) / (2 * q), np.cos(w)
    if kind == "peak":
        b = [1 + alpha * A, -2 * c, 1 - alpha * A]
        a = [1 + alpha / A, -2 * c, 1 - alpha / A]
    else:
        s = 1.0 if kind == "low" else -1.0  # the high shelf is the low shelf mirrored
        r = 2 * np.sqrt(A) * alpha
        b = [
            A * ((A + 1) - s * (A - 1) * c + r),
            s * 2 * A * ((A - 1) - s * (A + 1) * c),
            A * ((A + 1) - s * (A - 1) * c - r),
        ]
        a = [(A + 1) + s * (A - 1) * c + r, -s * 2 * ((A - 1) + s * (A + 1) * c), (A + 1) + s * (A - 1) * c - r]
    return np.array(b + a) / a[0]


def mic_colouration(
    audio: np.ndarray, rng: np.random.Generator, max_db: float = 6.0, sr: int = SAMPLE_RATE
) -> np.ndarray:
    """A gentle random EQ: 1-2 peaking filters (200 Hz-5 kHz, Q 0.7-2) and, each half the time, a
    low shelf (100-400 Hz) and a high shelf (2-6 kHz), all within +-max_db. Real microphones, laptop
    chassis and phone ports are far from flat, and the model should not learn the synthesiser's
    spectral balance. Run forward and backward with half the gain each way: zero phase, so the
    speech does not move in time, and exactly the drawn gain."""
    x = np.asarray(audio, np.float32).reshape(-1)

    def half_gain() -> float:
        return rng.uniform(-max_db, max_db) / 2

    rows = [
        _biquad("peak", float(np.exp(rng.uniform(np.log(200), np.log(5000)))), half_gain(), rng.uniform(0.7, 2.0), sr)
        for _ in range(int(rng.integers(1, 3)))
    ]
    if rng.random() < 0.5:
        rows.append(_biquad("low", rng.uniform(100, 400), half_gain(), 0.707, sr))
    if rng.random() < 0.5:
        rows.append(_biquad("high", min(rng.uniform(2000, 6000), 0.4 * sr), half_gain(), 0.707, sr))
    return _zero_phase(np.array(rows), x)


def apply_gain(audio: np.ndarray, gain_db: float) -> np.ndarray:
    """Recording level, with the hard clipping a too-hot input gets at the converter."""
    return np.clip(np.asarray(audio, np.float32) * np.float32(10 ** (gain_db / 20)), -1.0, 1.0)


def laptop_microphone(audio: np.ndarray, rng: np.random.Generator, sr: int = SAMPLE_RATE) -> np.ndarray:
    """A laptop's built-in microphone at arm's length, in physical order and with fixed settings (rng draws only
    the room's and the noise's fine structure):
    1. a small office: `room_reverb`, RT60 0.35 s, direct-to-reverberant ratio +4 dB;
    2. the laptop's fan and the room: 1/f^1.5 noise at 20 dB SNR;
    3. the capsule and its chassis port: high-pass at 200 Hz (a tiny capsule has no bass; 2nd order run both
       ways), +6 dB resonance at 3.5 kHz (Q 1.5, the port), -3 dB at 800 Hz (Q 1);
    4. the band of the built-in DSP: low-pass at 7 kHz (3rd order run both ways);
    5. 16-bit PCM.
    Every filter is zero-phase (the speech stays where its labels are)."""
    x = np.asarray(audio, np.float32).reshape(-1)
    if len(x) == 0:
        return x.copy()
    y = room_reverb(x, rng, rt60=0.35, drr_db=4.0, sr=sr)
    y = mix_at_snr(y, coloured_noise(len(y), 1.5, rng), 20.0)
    rows = [
        signal.butter(2, 200.0, "highpass", fs=sr, output="sos")[0],
        _biquad("peak", 3500.0, 3.0, 1.5, sr),  # half the gain each way: zero phase gives +6 dB
        _biquad("peak", 800.0, -1.5, 1.0, sr),
    ]
    y = _zero_phase(np.concatenate([np.array(rows), signal.butter(3, 7000.0, "lowpass", fs=sr, output="sos")]), y)
    return (np.round(np.clip(y, -1.0, 1.0) * 32767.0) / 32767.0).astype(np.float32)


def device_microphone(audio: np.ndarray, rng: np.random.Generator, sr: int = SAMPLE_RATE) -> np.ndarray:
    """A random small built-in microphone (laptop, phone, webcam): a capsule with no bass (high-pass
    100-350 Hz), a chassis-port resonance (+2..+8 dB at 2-5 kHz), a mid dip (0..-4 dB at 600-1200 Hz) and
    the band of its DSP (low-pass 5-8 kHz). Zero phase, like every filter here."""
    x = np.asarray(audio, np.float32).reshape(-1)
    if len(x) == 0:
        return x.copy()
    rows = [
        signal.butter(1, rng.uniform(100.0, 350.0), "highpass", fs=sr, output="sos")[0],
        _biquad("peak", rng.uniform(2000.0, 5000.0), rng.uniform(1.0, 4.0), rng.uniform(1.0, 2.5), sr),
        _biquad("peak", rng.uniform(600.0, 1200.0), -rng.uniform(0.0, 2.0), 1.0, sr),
    ]
    low_pass = signal.butter(2, min(rng.uniform(5000.0, 8000.0), 0.45 * sr), "lowpass", fs=sr, output="sos")
    return _zero_phase(np.concatenate([np.array(rows), low_pass]), x)


# --- the chain -------------------------------------------------------------------------------


def channel_augment(
    audio: np.ndarray,
    rng: np.random.Generator,
    cfg: ChannelConfig | None = None,
    sr: int = SAMPLE_RATE,
    babble_pool: Sequence[np.ndarray] | None = None,
) -> np.ndarray:
    """A random recording chain in physical order: room (reverb), background noise, microphone
    (EQ), level (gain + clipping, always), then transmission (telephone, codec). Each stage is
    drawn with its probability in cfg, and a clip that drew none of the degrading stages gets one
    of them anyway, so no clip reaches the model clean. Deterministic for a given rng state.
    Returns float32 of the input length in [-1, 1]; silent and very short clips are fine, and a
    codec that refuses an input just leaves that step out."""
    cfg = cfg or ChannelConfig()
    x = np.nan_to_num(np.asarray(audio, np.float32).reshape(-1))
    n = len(x)
    if n == 0:
        return x
    codecs = [c for c in cfg.codec_kbps if c in available_codecs() and cfg.codec_kbps[c]]
    p = {
        "reverb": cfg.p_reverb,
        "noise": cfg.p_noise,
        "eq": cfg.p_eq,
        "telephone": cfg.p_telephone,
        "codec": cfg.p_codec if codecs else 0.0,
    }
    p.update({k: v for k, v in (("device", cfg.p_device), ("narrowband", cfg.p_narrowband)) if v > 0})
    on = {k: rng.random() < v for k, v in p.items()}
    if not any(on.values()) and sum(p.values()) > 0:
        names = list(p)
        w = np.array([p[k] for k in names])
        on[names[int(rng.choice(len(names), p=w / w.sum()))]] = True

    if on["reverb"]:
        x = room_reverb(x, rng, rng.uniform(*cfg.rt60), rng.uniform(*cfg.drr_db), sr)
    if on["noise"]:
        kinds = [k for k in cfg.noise_kinds if k != "babble" or babble_pool]
        kind = kinds[int(rng.integers(len(kinds)))] if kinds else "pink"
        x = mix_at_snr(x, make_noise(kind, n, rng, sr, babble_pool), rng.uniform(*cfg.snr_db))
    if on["eq"]:
        x = mic_colouration(x, rng, cfg.eq_db, sr)
    if on.get("device"):
        x = device_microphone(x, rng, sr)
    x = apply_gain(x, rng.uniform(*cfg.gain_db))
    if on["telephone"]:
        x = telephone(x, sr, law=("mu", "a", None)[int(rng.integers(3))])
    elif on.get("narrowband"):
        x = narrowband(x, sr, rate=cfg.narrowband_rates[int(rng.integers(len(cfg.narrowband_rates)))])
    if on["codec"]:
        import av

        codec = codecs[int(rng.integers(len(codecs)))]
        kbps = cfg.codec_kbps[codec][int(rng.integers(len(cfg.codec_kbps[codec])))]
        try:
            x = codec_round_trip(x, codec, kbps, sr)
        except (av.FFmpegError, ValueError):
            pass  # an encoder that refuses this input: keep the step's input
    return np.clip(np.nan_to_num(x), -1.0, 1.0).astype(np.float32)


def augment_waveform(
    audio: np.ndarray,
    rng: np.random.Generator,
    cfg: AugmentConfig | None = None,
    sr: int = SAMPLE_RATE,
    babble_pool: Sequence[np.ndarray] | None = None,
) -> np.ndarray:
    """Everything except speed (which also changes the motion): reverb, band limit, noise, gain;
    or, when cfg.channel is set, `channel_augment` with it instead."""
    cfg = cfg or AugmentConfig()
    if cfg.channel is not None:
        return channel_augment(audio, rng, cfg.channel, sr, babble_pool)
    x = audio.astype(np.float32)
    if rng.random() < cfg.p_reverb:
        x = reverb(x, rng.uniform(0.1, 0.6), rng.uniform(0.2, 0.6), rng, sr)
    if rng.random() < cfg.p_band:
        x = band_limit(
            x,
            rng.uniform(60, 400) if rng.random() < 0.7 else None,
            rng.uniform(3000, 7500) if rng.random() < 0.7 else None,
            sr,
        )
    if rng.random() < cfg.p_noise:
        x = add_noise(x, rng.uniform(*cfg.snr_db), float(rng.choice([0.0, 1.0, 2.0])), rng)
    if rng.random() < cfg.p_gain:
        x = x * 10 ** (rng.uniform(-12, 6) / 20)
    return np.clip(x, -1.0, 1.0).astype(np.float32)


def augment_example(
    ex: dict,
    rng: np.random.Generator,
    cfg: AugmentConfig | None = None,
    sr: int = SAMPLE_RATE,
    fps: int = FPS,
    babble_pool: Sequence[np.ndarray] | None = None,
) -> dict:
    """ex: {'audio' (S,), 'vertices' (T,V,3), 'lip_weights' (T,), 'phones' (T,) int, ...} -> augmented copy.
    babble_pool: other utterances for babble noise (channel augmentation only)."""
    cfg = cfg or AugmentConfig()
    ex = dict(ex)
    if rng.random() < cfg.p_speed:
        r = rng.uniform(*cfg.speed_range)  # r > 1: faster, shorter
        T = ex["vertices"].shape[0]
        T2 = max(2, int(round(T / r)))
        ex["vertices"] = resample_time(ex["vertices"], T2)
        ex["lip_weights"] = resample_time(ex["lip_weights"], T2)
        idx = np.clip(np.round(np.linspace(0, T - 1, T2)).astype(int), 0, T - 1)
        ex["phones"] = ex["phones"][idx]
        ex["audio"] = resample_time(ex["audio"], int(round(T2 * sr / fps)))
    ex["audio"] = augment_waveform(ex["audio"], rng, cfg, sr, babble_pool)
    return ex


class SpecAugment:
    """Training-time augmentation of normalised log-mel (B, n_mels, N): VTLP warp + frequency masks."""

    def __init__(self, cfg: AugmentConfig | None = None, seed: int = 0):
        self.cfg = cfg or AugmentConfig()
        self.gen = torch.Generator().manual_seed(seed)

    def _u(self, n, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(n, generator=self.gen)

    def __call__(self, mel: torch.Tensor) -> torch.Tensor:
        B, M, N = mel.shape
        c = self.cfg
        alpha = torch.where(self._u(B) < c.p_vtlp, self._u(B, *c.vtlp_range), torch.ones(B))
        src = (torch.arange(M, dtype=mel.dtype)[None, :] * alpha[:, None]).clamp(0, M - 1)  # (B,M)
        i0 = src.floor().long()
        i1 = (i0 + 1).clamp(max=M - 1)
        w = (src - i0).unsqueeze(-1)
        g0 = torch.gather(mel, 1, i0.unsqueeze(-1).expand(B, M, N))
        g1 = torch.gather(mel, 1, i1.unsqueeze(-1).expand(B, M, N))
        mel = g0 * (1 - w) + g1 * w
        keep = torch.ones(B, M, 1, dtype=mel.dtype)
        for _ in range(2):
            width = (self._u(B) * c.freq_mask_bins).long()
            start = (self._u(B) * (M - c.freq_mask_bins)).long()
            on = self._u(B) < c.p_freq_mask
            bins = torch.arange(M)[None, :]
            m = (bins >= start[:, None]) & (bins < (start + width)[:, None]) & on[:, None]
            keep = keep * (~m).unsqueeze(-1).to(mel.dtype)
        return mel * keep
