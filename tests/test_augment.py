"""Channel augmentation (model/augment.py): every step keeps the clip's length and timing, really
degrades it, and holds up on silence and tiny clips. Real PyAV codecs throughout, no mocks.

Timing is the property that matters most: the phone and motion labels are per video frame, so
alignment is checked with sharp onsets (clicks and chirp bursts over a speech-like signal) and
must be better than 1 ms for every codec at both ends of its bitrate range."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from imitator.model.augment import (
    CHANNEL_PRESETS,
    AugmentConfig,
    ChannelConfig,
    apply_gain,
    augment_example,
    available_codecs,
    babble_noise,
    channel_augment,
    channel_preset,
    codec_delay,
    codec_round_trip,
    compand_quantise,
    device_microphone,
    laptop_microphone,
    mains_hum,
    make_noise,
    mic_colouration,
    mix_at_snr,
    narrowband,
    room_impulse_response,
    room_reverb,
    telephone,
)

SR = 16000
MS = SR // 1000
BITRATE_EXTREMES = [(c, k) for c, ks in ChannelConfig().codec_kbps.items() for k in (min(ks), max(ks))]


def speech_like(n: int, rng: np.random.Generator) -> np.ndarray:
    """Voiced syllables (a glottal pulse train at a wandering 100-180 Hz through three formants)
    alternating with fricative noise: what the codecs are tuned for, unlike plain noise."""
    t = np.arange(n) / SR
    f0 = 140 + 40 * np.sin(2 * np.pi * rng.uniform(0.3, 1.0) * t)
    voiced = (np.diff(np.floor(np.cumsum(f0 / SR)), prepend=0) > 0).astype(float)
    for freq, bw in [(rng.uniform(500, 800), 80), (rng.uniform(1000, 1800), 100), (2600, 150)]:
        r, th = np.exp(-np.pi * bw / SR), 2 * np.pi * freq / SR
        voiced = signal.lfilter([1 - r], [1, -2 * r * np.cos(th), r * r], voiced)
    syll = np.sin(2 * np.pi * rng.uniform(2.5, 4.0) * t + rng.uniform(0, 6))
    fric = signal.sosfilt(signal.butter(2, 3000, "highpass", fs=SR, output="sos"), rng.standard_normal(n))
    x = voiced / np.abs(voiced).max() * np.clip(syll, 0, None) ** 0.5 + 0.08 * fric * (syll < -0.6)
    return (0.4 * x / np.abs(x).max()).astype(np.float32)


def onset_signal(seconds: float = 3.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Speech-like signal plus irregular clicks and 20 ms up-chirps; returns (signal, click indices)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * SR)
    x = speech_like(n, rng) * 0.6
    clicks = np.sort(rng.choice(np.arange(2000, n - 2000, 800), 10, replace=False))
    x[clicks] += 0.5
    t = np.arange(20 * MS) / SR
    for start in rng.choice(np.arange(2000, n - 2000, 500), 5, replace=False):
        x[start : start + len(t)] += 0.3 * signal.chirp(t, 200, t[-1], 6000)
    return np.clip(x, -1, 1).astype(np.float32), clicks


def lag_samples(y: np.ndarray, x: np.ndarray) -> float:
    """Lag of y behind x at the cross-correlation peak, sub-sample by parabolic interpolation."""
    cc = signal.correlate(y.astype(np.float64), x.astype(np.float64), mode="full", method="fft")
    k = int(np.argmax(cc))
    a, b, c = cc[k - 1], cc[k], cc[k + 1]
    return k - (len(x) - 1) + 0.5 * (a - c) / (a - 2 * b + c)


def local_lag(y: np.ndarray, x: np.ndarray, at: int, half: int = 20 * MS, search: int = 5 * MS) -> int:
    """Lag of y behind x over the 40 ms around sample `at` (searching +-5 ms)."""
    ref = x[at - half : at + half].astype(np.float64)
    scores = [np.dot(y[at - half + k : at + half + k], ref) for k in range(-search, search + 1)]
    return int(np.argmax(scores)) - search


def band_energy(x: np.ndarray, lo: float, hi: float) -> float:
    f, p = signal.welch(x, SR, nperseg=1024)
    return float(p[(f >= lo) & (f < hi)].sum())


def snr_db(clean: np.ndarray, noisy: np.ndarray) -> float:
    c = clean.astype(np.float64)
    return 10 * np.log10(np.sum(c**2) / np.sum((noisy.astype(np.float64) - c) ** 2))


# --- codecs ----------------------------------------------------------------------------------


def test_pyav_offers_mp3_aac_and_opus():
    assert set(available_codecs()) == {"mp3", "aac", "opus"}


@pytest.mark.parametrize("codec,kbps", BITRATE_EXTREMES)
def test_codec_round_trip_is_aligned_and_degraded(codec, kbps):
    x, clicks = onset_signal()
    y = codec_round_trip(x, codec, kbps)
    assert y.dtype == np.float32 and y.shape == x.shape and np.isfinite(y).all()
    assert abs(lag_samples(y, x)) < 1 * MS  # whole-signal alignment < 1 ms
    for c in clicks:  # and locally, at every click
        assert abs(local_lag(y, x, c)) < 1 * MS
    # Really degraded, yet still the same signal: waveform SNR well below transparent.
    s = snr_db(x, y)
    assert -3.0 < s < 25.0, s
    assert np.corrcoef(x, y)[0, 1] > 0.5
    if kbps == min(ChannelConfig().codec_kbps[codec]):  # lowest bitrates drop the top band
        assert band_energy(y, 6500, 8000) < 0.01 * band_energy(x, 6500, 8000)


def test_codec_delay_is_the_known_priming_and_rejects_bad_arguments():
    # The AAC encoder's 1024 priming samples reach the output; FFmpeg's MP3 and Opus decoders
    # already drop LAME's and Opus's own (Opus's narrowband mode is a couple of samples later).
    assert codec_delay("aac", 32) == 1024
    assert codec_delay("mp3", 32) == 0
    assert abs(codec_delay("opus", 8)) <= 3 and codec_delay("opus", 32) == 0
    with pytest.raises(ValueError):
        codec_round_trip(np.zeros(1600, np.float32), "mp3", 32000)  # bit/s, not kbit/s
    with pytest.raises(ValueError):
        codec_round_trip(np.zeros(1600, np.float32), "vorbis", 32)


@pytest.mark.parametrize("n", [0, 1, 10, 3200])
def test_codecs_on_tiny_and_silent_clips(n):
    for codec, kbps in BITRATE_EXTREMES:
        y = codec_round_trip(np.zeros(n, np.float32), codec, kbps)
        assert y.shape == (n,) and np.isfinite(y).all() and np.abs(y).max(initial=0) < 1e-3


# --- telephone -------------------------------------------------------------------------------


@pytest.mark.parametrize("law", ["mu", "a", None])
def test_telephone_is_narrowband_and_aligned(law):
    noise = (np.random.default_rng(0).standard_normal(3 * SR) * 0.1).astype(np.float32)
    y = telephone(noise, SR, law=law)
    assert y.shape == noise.shape and y.dtype == np.float32
    assert band_energy(y, 4000, 8000) < 1e-4 * band_energy(noise, 4000, 8000)  # > 40 dB down
    assert band_energy(y, 0, 150) < 0.03 * band_energy(noise, 0, 150)
    assert 0.7 < band_energy(y, 500, 3000) / band_energy(noise, 500, 3000) < 1.3
    x, _ = onset_signal(seed=1)
    assert abs(lag_samples(telephone(x, SR, law=law), x)) < 1 * MS


def test_narrowband_keeps_the_low_band_and_cuts_above_4_khz():
    noise = (np.random.default_rng(0).standard_normal(3 * SR) * 0.1).astype(np.float32)
    y = narrowband(noise, SR)
    assert y.shape == noise.shape and y.dtype == np.float32
    assert band_energy(y, 4300, 8000) < 1e-3 * band_energy(noise, 4300, 8000)  # the 8 kHz resampler's edge
    assert 0.8 < band_energy(y, 50, 250) / band_energy(noise, 50, 250) < 1.2  # unlike the telephone: no 300 Hz edge
    assert 0.8 < band_energy(y, 500, 3000) / band_energy(noise, 500, 3000) < 1.2
    x, _ = onset_signal(seed=2)
    assert abs(lag_samples(narrowband(x, SR), x)) < 1 * MS
    assert narrowband(np.zeros(0, np.float32)).size == 0


def test_laptop_microphone_is_the_documented_chain():
    rng = np.random.default_rng(0)
    noise = (rng.standard_normal(3 * SR) * 0.1).astype(np.float32)
    y = laptop_microphone(noise, np.random.default_rng(1), SR)
    assert y.shape == noise.shape and y.dtype == np.float32
    gain = {b: band_energy(y, *b) / band_energy(noise, *b) for b in [(50, 120), (700, 900), (3200, 3800), (7600, 8000)]}
    assert gain[(50, 120)] < 0.1  # no bass from a tiny capsule
    assert gain[(3200, 3800)] > 2.0 * gain[(700, 900)]  # the port resonance over the 800 Hz dip
    assert gain[(7600, 8000)] < 1e-2  # the DSP's 7 kHz band
    x, _ = onset_signal(seed=3)
    assert abs(lag_samples(laptop_microphone(x, np.random.default_rng(2), SR), x)) < 1 * MS  # labels stay aligned
    y2 = laptop_microphone(noise, np.random.default_rng(1), SR)
    assert np.array_equal(y, y2)  # seeded
    assert np.array_equal(np.round(y * 32767) / 32767, y.astype(np.float64))  # 16-bit


def test_companding_keeps_quiet_speech_precise_with_8_bits():
    t = np.arange(SR) / SR
    for law in ("mu", "a"):
        for amp in (0.7, 0.01):
            x = (amp * np.sin(2 * np.pi * 440 * t)).astype(np.float32)
            y = compand_quantise(x, law)
            assert len(np.unique(y)) <= 256
            assert snr_db(x, y) > 25  # uniform 8-bit would give ~10 dB at 0.01


# --- room ------------------------------------------------------------------------------------


@pytest.mark.parametrize("rt60,drr", [(0.15, 12.0), (0.4, 3.0), (0.8, -3.0)])
def test_room_impulse_response(rt60, drr):
    ir = room_impulse_response(rt60, drr, np.random.default_rng(3)).astype(np.float64)
    assert ir[0] == 1.0 and np.abs(ir[1:]).max() < 1.0  # direct path first and loudest
    assert not ir[1 : 5 * MS].any()  # nothing before 5 ms
    assert abs(10 * np.log10(1.0 / np.sum(ir[1:] ** 2)) - drr) < 1.0
    tail = ir[60 * MS :]
    edc = 10 * np.log10(np.cumsum(tail[::-1] ** 2)[::-1] / np.sum(tail**2))
    rt60_est = 3 * (np.argmax(edc < -25) - np.argmax(edc < -5)) / SR  # T20 (Schroeder)
    assert 0.8 * rt60 < rt60_est < 1.15 * rt60


def test_room_reverb_keeps_length_peak_and_timing():
    x, _ = onset_signal(seed=2)
    for s in range(4):
        rng = np.random.default_rng(s)
        y = room_reverb(x, rng, rng.uniform(0.15, 0.8), rng.uniform(-3, 12))
        assert y.shape == x.shape and abs(np.abs(y).max() - np.abs(x).max()) < 1e-4
        assert abs(lag_samples(y, x)) < 1 * MS
        assert snr_db(x, y) < 15  # audibly reverberant
    assert not room_reverb(np.zeros(100, np.float32), rng, 0.5, 0.0).any()


# --- noise -----------------------------------------------------------------------------------


def test_noise_is_mixed_at_exact_snr():
    rng = np.random.default_rng(0)
    x = speech_like(4 * SR, rng)
    pool = [speech_like(int(SR * d), np.random.default_rng(10 + i)) for i, d in enumerate((0.8, 2.0, 5.0, 1.3))]
    for kind in ("white", "pink", "brown", "babble", "hum"):
        for target in (5.0, 17.0, 30.0):
            noise = make_noise(kind, len(x), rng, SR, pool)
            assert noise.shape == x.shape and abs(np.sqrt(np.mean(noise.astype(np.float64) ** 2)) - 1) < 1e-3
            assert abs(snr_db(x, mix_at_snr(x, noise, target)) - target) < 0.5, (kind, target)
    # Through the whole chain (only noise, unit gain, quiet enough never to clip).
    cfg = ChannelConfig(p_codec=0, p_telephone=0, p_reverb=0, p_noise=1, p_eq=0, gain_db=(0.0, 0.0))
    for s in range(10):
        y = channel_augment(0.3 * x, np.random.default_rng(s), cfg, SR, pool)
        assert 4.5 < snr_db(0.3 * x, y) < 30.5


def test_babble_and_hum_are_what_they_claim():
    rng = np.random.default_rng(1)
    pool = [speech_like(SR // 2, np.random.default_rng(i)) for i in range(3)]  # shorter than the clip
    b = babble_noise(3 * SR, pool, rng)
    assert b is not None and b.shape == (3 * SR,) and np.isfinite(b).all()
    assert babble_noise(SR, [np.zeros(SR)], rng) is None
    fallback = make_noise("babble", SR, rng, SR, None)  # no pool: pink noise instead
    assert np.isfinite(fallback).all() and abs(np.sqrt(np.mean(fallback**2)) - 1) < 1e-3
    for s in range(4):
        hum = mains_hum(4 * SR, np.random.default_rng(s))
        f, p = signal.periodogram(hum, SR, window="hann")
        peak = f[np.argmax(p)]
        assert min(abs(peak - k * base) for base in (50, 60) for k in range(1, 13)) < 1.0
        assert p[(f < 40)].sum() < 1e-3 * p.sum()


# --- microphone and level --------------------------------------------------------------------


def test_mic_colouration_is_gentle_and_zero_phase():
    imp = np.zeros(8193, np.float32)
    imp[4096] = 1.0
    for s in range(6):
        h = mic_colouration(imp, np.random.default_rng(s), 6.0).astype(np.float64)
        assert int(np.argmax(np.abs(h))) == 4096 and np.allclose(h, h[::-1], atol=1e-4)
        mag = 20 * np.log10(np.abs(np.fft.rfft(h)) + 1e-12)
        f = np.fft.rfftfreq(len(h), 1 / SR)
        band = mag[(f > 80) & (f < 7000)]
        assert np.abs(band).max() < 24 and np.ptp(band) > 0.5


def test_gain_clips_at_full_scale():
    x = np.sin(np.linspace(0, 60, SR)).astype(np.float32) * 0.9
    assert np.abs(apply_gain(x, 6.0)).max() == 1.0
    np.testing.assert_allclose(apply_gain(x, -18.0), x * 10 ** (-18 / 20), rtol=1e-5)


# --- the chain -------------------------------------------------------------------------------

ALL_ON = ChannelConfig(p_codec=1, p_telephone=1, p_reverb=1, p_noise=1, p_eq=1)


def test_channel_augment_deterministic_aligned_and_always_degrading():
    x, _ = onset_signal(seconds=2.0, seed=3)
    pool = [speech_like(SR, np.random.default_rng(20 + i)) for i in range(4)]
    outs = []
    for s in range(30):
        y = channel_augment(x, np.random.default_rng(s), babble_pool=pool)
        assert y.dtype == np.float32 and y.shape == x.shape
        assert np.isfinite(y).all() and np.abs(y).max() <= 1.0
        assert abs(lag_samples(y, x)) < 1 * MS
        scale = np.dot(y, x) / np.dot(x, x)  # not just a gain change
        assert np.sum((y - scale * x) ** 2) > 1e-4 * np.sum(y**2)
        outs.append(y)
    again = channel_augment(x, np.random.default_rng(7), babble_pool=pool)
    assert np.array_equal(again, outs[7])
    assert not np.array_equal(outs[7], outs[8])
    for s in range(4):  # codecs included
        a, b = (channel_augment(x, np.random.default_rng(s), ALL_ON, babble_pool=pool) for _ in range(2))
        assert np.array_equal(a, b)


@pytest.mark.parametrize("n", [0, 1, 10, 3200, 4 * SR])
@pytest.mark.parametrize("kind", ["silence", "speech"])
def test_channel_augment_on_silence_and_short_clips(n, kind):
    x = np.zeros(n, np.float32) if kind == "silence" else speech_like(max(n, SR), np.random.default_rng(0))[:n]
    pool = [speech_like(SR, np.random.default_rng(9))]
    for cfg in (ChannelConfig(), ALL_ON):
        for s in range(3):
            y = channel_augment(x, np.random.default_rng(s), cfg, babble_pool=pool)
            assert y.dtype == np.float32 and y.shape == (n,)
            assert np.isfinite(y).all() and np.abs(y).max(initial=0) <= 1.0
            if kind == "silence":
                assert np.abs(y).max(initial=0) < 1e-3


def test_channel_augment_survives_nan_and_loud_input():
    x = speech_like(SR, np.random.default_rng(4)) * 10
    x[100:110] = np.nan
    y = channel_augment(x, np.random.default_rng(0), ALL_ON)
    assert np.isfinite(y).all() and np.abs(y).max() <= 1.0


def test_augment_example_with_channel_config_keeps_alignment():
    rng = np.random.default_rng(0)
    T = 60
    ex = {
        "audio": speech_like(32000, rng),
        "vertices": np.zeros((T, 5, 3), np.float32),
        "lip_weights": np.zeros(T, np.float32),
        "phones": np.zeros(T, np.int64),
    }
    cfg = AugmentConfig(p_speed=1.0, channel=ChannelConfig())
    for _ in range(4):
        out = augment_example(ex, rng, cfg, babble_pool=[speech_like(SR, rng)])
        T2 = out["vertices"].shape[0]
        assert len(out["audio"]) == round(T2 * SR / 30) and out["audio"].dtype == np.float32
        assert np.isfinite(out["audio"]).all() and np.abs(out["audio"]).max() <= 1.0


def test_device_microphone_has_no_bass_no_top_band_and_keeps_timing():
    noise = (np.random.default_rng(0).standard_normal(3 * SR) * 0.1).astype(np.float32)
    x, _ = onset_signal(seed=4)
    outs = []
    for s in range(5):
        y = device_microphone(noise, np.random.default_rng(s), SR)
        assert y.shape == noise.shape and y.dtype == np.float32
        assert band_energy(y, 20, 60) < 0.3 * band_energy(noise, 20, 60)  # a capsule with no bass
        assert band_energy(y, 7800, 8000) < 0.5 * band_energy(noise, 7800, 8000)  # the DSP's band
        assert 0.3 < band_energy(y, 1500, 2500) / band_energy(noise, 1500, 2500) < 3.0  # the voice band stays
        assert abs(lag_samples(device_microphone(x, np.random.default_rng(s), SR), x)) < 1 * MS
        outs.append(y)
    assert not np.array_equal(outs[0], outs[1])  # randomised, unlike the fixed benchmark channel
    assert device_microphone(np.zeros(0, np.float32), np.random.default_rng(0)).size == 0


def test_channel_presets_default_is_the_plain_config_and_wide_runs_its_stages():
    assert CHANNEL_PRESETS == ("default", "wide")
    assert channel_preset("default") == ChannelConfig()
    with pytest.raises(ValueError, match="unknown channel preset"):
        channel_preset("studio")
    x, _ = onset_signal(seconds=2.0, seed=5)
    pool = [speech_like(SR, np.random.default_rng(30))]
    only = {
        "device": ChannelConfig(p_codec=0, p_telephone=0, p_reverb=0, p_noise=0, p_eq=0, p_device=1),
        "narrowband": ChannelConfig(p_codec=0, p_telephone=0, p_reverb=0, p_noise=0, p_eq=0, p_narrowband=1),
    }
    for stage, cfg in only.items():
        y = channel_augment(x, np.random.default_rng(0), cfg, babble_pool=pool)
        assert y.shape == x.shape and abs(lag_samples(y, x)) < 1 * MS, stage
        scale = np.dot(y, x) / np.dot(x, x)
        assert np.sum((y - scale * x) ** 2) > 1e-4 * np.sum(y**2), stage  # the stage ran
    y = channel_augment(x, np.random.default_rng(0), only["narrowband"])

    def top_over_voice(z: np.ndarray) -> float:  # a ratio, so the chain's random gain drops out
        return band_energy(z, 6500, 8000) / band_energy(z, 500, 3000)

    assert top_over_voice(y) < 0.1 * top_over_voice(x)  # carried at 12 kHz or less
    wide = channel_preset("wide")
    for s in range(20):
        y = channel_augment(x, np.random.default_rng(s), wide, babble_pool=pool)
        assert y.shape == x.shape and np.isfinite(y).all() and abs(lag_samples(y, x)) < 1 * MS


def test_the_default_chain_draws_as_before_presets_existed():
    """The wide preset's stages are off in the default: its draws, hence the shipped feature cache, are unchanged."""
    x, _ = onset_signal(seconds=1.0, seed=6)
    pool = [speech_like(SR, np.random.default_rng(31))]
    off = dict(p_device=0.0, p_narrowband=0.0)
    for s in range(6):
        a = channel_augment(x, np.random.default_rng(s), ChannelConfig(**off), babble_pool=pool)
        b = channel_augment(x, np.random.default_rng(s), babble_pool=pool)
        assert np.array_equal(a, b)


def test_feature_cache_keys_per_preset_and_the_cli_refuses_an_unknown_one(tmp_path):
    from typer.testing import CliRunner

    from imitator.cli import app
    from imitator.model.features import cache_key

    # the default's key is the one the shipped run's cache had before presets existed
    assert cache_key(3, 0)[0] == cache_key(3, 0, "default")[0] == "a0242a4ee42e9cbf"
    wide, recipe = cache_key(3, 0, "wide")
    assert wide != cache_key(3, 0)[0] and recipe["channel_preset"] == "wide" and recipe["channel"]["p_device"] > 0
    for args in (
        ["features", str(tmp_path), "--channel", "studio"],
        ["train", str(tmp_path), "--out", str(tmp_path / "r"), "--feature-channel", "studio"],
    ):
        res = CliRunner().invoke(app, args)
        said = " ".join(res.output.replace("│", " ").split())  # however rich wraps its box
        assert res.exit_code == 2 and "unknown channel preset 'studio'" in said, res.output
    assert not (tmp_path / "r").exists() and not (tmp_path / ".features").exists()  # nothing made
