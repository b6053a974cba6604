"""The fast runtime: audio -> Animation with onnxruntime on CPU (numpy + onnxruntime only, no torch).

Pipeline (files from `imitator export`, see export/model.py):

    audio (S,) --front end--> normalised features of the whole clip
        whisper encoder (shipped): Whisper's log-mel in numpy (runtime/whisper_mel.py), floored at the
                                   clip's maximum; source frames at 50 Hz (two mel frames each)
        mel encoder:               audio_frontend.onnx (chunked, exact) -> log-mel -> global mean/std; 100 Hz
      --[whisper_encoder.onnx: frozen Whisper] audio_encoder.onnx (per window, with context)--> features (T,64)
      --viseme_loop.onnx | viseme_step.onnx (per window, KV cache)--> visemes (T,64)
      --motion_decoder.onnx--> coefficients (T,64), vertices (T,V,3)

Long audio, bounded memory and time: encoder windows + a rolling KV cache
-------------------------------------------------------------------------
* the front end is computed in exact chunks (it is local) and normalised over the *whole* clip, exactly
  as the model normalises a clip (Whisper: the floor 8 below the clip's maximum; mel: mean/std);
* the audio encoder runs on windows of `encoder_window_frames` (default 600 = 20 s) motion frames with
  `context_frames` (default 90 = 3 s) of extra audio on each side, on the same global sampling grid.
  A clip that fits in one window is encoded exactly as the torch model encodes it (never padded: a 10 s
  clip costs 10 s of Whisper, not its 30 s window). Whisper's positional table ends at 30 s, and a
  window with its context is at most 26 s. Otherwise the
  encoder's convolutions are still exact (local, inside the context) and only its transformer
  attention is truncated to window + context; neighbouring windows overlap by
  `encoder_overlap_frames` (default 30 = 1 s) and their features are crossfaded with a raised cosine;
* the viseme decoder runs once over the whole clip, continuously (no restarts, hence no seams), in
  Loop calls of `decoder_chunk_frames` (default 300 = 10 s) that hand the state (previous output, KV
  cache, position) on. Positions keep growing like in the torch model (the sinusoidal PE has no length
  cap). The KV cache is rolling: between chunks it is trimmed to the first `cache_sink` positions
  (default 4; the start token acts as an attention sink, which is why they are kept, as in
  StreamingLLM) plus the most recent ones, `max_cache_frames` in all (default 1800 = 60 s), so a frame
  attends to the sink plus the last 60-70 s. Up to `max_cache_frames` frames nothing is trimmed and
  decoding is *exact* (== torch's O(T^2) full-prefix recompute, <= 1e-5); beyond, frames no longer
  attend to audio more than ~60 s back (not exact, but far more history than any training clip has),
  and per-frame cost and cache memory stay bounded (linear total time);
* the motion decoder is per frame and runs in chunks (exact).

Memory is O(window) for the models plus the O(T) feature/output arrays (300 s: 9000 x 468 x 3 float32
vertices = 50 MB).
"""

from __future__ import annotations

import json
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from imitator.constants import num_frames_for

from .animation import Animation
from .profile import BASIS_FILE, MOTION_FILE, Profile

if TYPE_CHECKING:
    from .whisper_stream import StreamingWhisper


# progress(stage, fraction): stage "encoder" | "decoder" | "motion", fraction in 0..1
Progress = Callable[[str, float], None]


class ModelFileMissing(RuntimeError):
    """A file the model directory should hold is not there (a set-up step was skipped)."""


# The frozen Whisper encoder's graphs keep their weights in this one file beside them (ONNX external data,
# export/shared_weights.py); onnxruntime finds it relative to the graph's directory.
WHISPER_WEIGHTS_FILE = "whisper_tiny_en.weights.bin"


def _whisper_session(path: Path, threads: int, missing: type[Exception]) -> Any:
    """A Whisper graph's session; `missing` (naming the command that writes them) when the graph or the weights
    file it points to is not there: neither is kept in git, set-up writes them from the pinned weights."""

    def hint(p: Path) -> Exception:
        return missing(f"{p} is missing: run `python -m imitator.export.whisper {p.parent}` (make setup does)")

    if not path.exists():
        raise hint(path)
    try:
        return _session(path, threads)
    except Exception as e:  # onnxruntime's own error names neither the file nor the fix
        weights = path.with_name(WHISPER_WEIGHTS_FILE)
        if not weights.exists():  # a graph exported inline (before the shared file) still loads above
            raise hint(weights) from e
        raise


def _session(path: Path, threads: int) -> Any:  # an onnxruntime.InferenceSession (onnxruntime ships no types)
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, int(threads))
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads <= 1:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    else:
        # Spinning speeds up a run's parallel sections, but by default the pool's threads go on spinning after
        # the run returns: with five sessions (five pools) and 2 cores, each one's spinning stole the cores from
        # the next model and from the transcript aligner (measured: alignment 169 ms alone, 621 ms right after
        # an animation). Stop spinning when a run ends.
        so.add_session_config_entry("session.force_spinning_stop", "1")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def mel_positions(num_mel: int, num_frames: int, grid: dict | None = None) -> np.ndarray:
    """Fractional mel-frame index sampled by each motion frame (model.audio_encoder.resample_linear):
    t*ratio + offset for a fixed-rate grid, (t+0.5)*N/T-0.5 for stretch-to-fit; clamped to [0, N-1]."""
    grid = grid or {"ratio": None}
    t = np.arange(num_frames, dtype=np.float32)
    if grid.get("ratio") is None:
        pos = (t + np.float32(0.5)) * np.float32(num_mel / num_frames) - np.float32(0.5)
    else:
        pos = t * np.float32(grid["ratio"]) + np.float32(grid.get("offset", 0.0))
    return np.clip(pos, 0.0, float(num_mel - 1)).astype(np.float32)


def _file_stats(directory: Path) -> tuple:
    return tuple(
        ((directory / f).stat().st_mtime_ns, (directory / f).stat().st_size) for f in (MOTION_FILE, BASIS_FILE)
    )


@dataclass(frozen=True)
class VersionedProfile:
    """A profile's serving version as the metadata store names it: its directory, the profile's id and the version
    number. Passed wherever a profile directory goes (it is os.PathLike), it makes the motion-decoder cache key on
    the version the database serves, not only on what the files look like: in fleet mode another host's enrolment
    swaps the version, and every replica reads the new number from the shared database on its next request, so
    its next animation loads the new decoder, even where file metadata is cached (NFS) and whatever the mtimes say.
    The profile id is the cache slot: a new version replaces the old one instead of sitting beside it."""

    directory: Path
    profile_id: str
    version: int

    def __fspath__(self) -> str:
        return str(self.directory)


# what names a style: a profile's exported directory, a served version of one, or None for the generic style
ProfileRef = Path | VersionedProfile | None


@dataclass
class _Motion:
    session: Any  # onnxruntime.InferenceSession
    basis: np.ndarray  # (K,V,3)
    bias: np.ndarray  # (V,3)
    template: np.ndarray  # (V,3)
    key: tuple
    base: np.ndarray | None = None  # template + bias, one object per motion (the GLB writer caches on it)


@dataclass
class DecoderState:
    """The viseme decoder's state between two calls: its previous output (1,d) and the rolling KV cache
    (1,heads,L,head_dim) each, L <= max_cache_frames once trimmed)."""

    prev: np.ndarray
    k: np.ndarray
    v: np.ndarray

    @property
    def cache_bytes(self) -> int:
        return int(self.k.nbytes + self.v.nbytes)


class Animator:
    """Sessions are created once; `animate` is thread-safe (ORT sessions allow concurrent `run`)."""

    def __init__(
        self,
        model_dir: Path,
        threads: int = 1,
        encoder_window_frames: int = 600,
        encoder_overlap_frames: int = 30,
        context_frames: int = 90,
        max_cache_frames: int = 1800,
        cache_sink: int = 4,
        decoder_chunk_frames: int = 300,
        motion_chunk_frames: int = 600,
        decoder_mode: str | None = None,
        profile_cache_size: int = 8,
        mel_chunk_frames: int = 6000,
        close_heard_bilabials: bool = True,
    ):
        self.model_dir = Path(model_dir)
        meta_path = self.model_dir / "metadata.json"
        if not meta_path.exists():
            raise FileNotFoundError(f"{meta_path} not found: export a model with `imitator export RUN --out DIR`")
        self.meta = json.loads(meta_path.read_text())
        self.threads = threads
        # Close the lips where the audio model's phone head hears an m/b/p the motion left open, and, for a
        # profile, where the generic style closes them (runtime/guide.py). False gives the models' raw output
        # (the export parity tests compare that).
        self.close_heard_bilabials = bool(close_heard_bilabials)
        self.fps = int(self.meta.get("fps", 30))
        self.sample_rate = int(self.meta.get("sample_rate", 16000))
        self.hop = int(self.meta.get("hop", 160))
        self.n_fft = int(self.meta.get("n_fft", 400))
        self.heads, self.head_dim, self.d = (
            int(self.meta["heads"]),
            int(self.meta["head_dim"]),
            int(self.meta["d_model"]),
        )
        if not 0 < encoder_overlap_frames < encoder_window_frames // 2:
            raise ValueError("need 0 < encoder_overlap_frames < encoder_window_frames / 2")
        if not 0 <= cache_sink < max_cache_frames:
            raise ValueError("need 0 <= cache_sink < max_cache_frames")
        self.encoder_window_frames, self.encoder_overlap_frames = (
            int(encoder_window_frames),
            int(encoder_overlap_frames),
        )
        self.context_frames = int(context_frames)
        self.max_cache_frames, self.cache_sink = int(max_cache_frames), int(cache_sink)
        self.decoder_chunk_frames, self.motion_chunk_frames = int(decoder_chunk_frames), int(motion_chunk_frames)
        self.mel_chunk_frames = int(mel_chunk_frames)
        self.decoder_mode = decoder_mode or self.meta.get("decoder_mode", "loop")
        d = self.model_dir
        # "logmel": the mel encoder's ONNX front end at 100 Hz; "whisper_mel": Whisper's log-mel in numpy,
        # whose encoder halves the rate (its source frames are 50 Hz, two mel frames each)
        self.frontend_kind = self.meta.get("frontend", "logmel")
        if self.frontend_kind not in ("logmel", "whisper_mel"):
            raise ValueError(f"{meta_path}: unknown frontend {self.frontend_kind!r}")
        self.mel_per_source = 2 if self.frontend_kind == "whisper_mel" else 1
        self.max_source_frames = self.meta.get("max_source_frames")
        self.frontend = _session(d / "audio_frontend.onnx", threads) if self.frontend_kind == "logmel" else None
        self.encoder = _session(d / "audio_encoder.onnx", threads)
        # the frozen Whisper encoder is a graph of its own (the same file for every model on it)
        self.whisper = None
        if self.frontend_kind == "whisper_mel":
            self.whisper = _whisper_session(d / "whisper_encoder.onnx", threads, FileNotFoundError)
        self._whisper_stream = None  # whisper_stream.onnx, loaded by the first stream
        self._whisper_batch: object | bool | None = None  # whisper_stream_batch.onnx (False: not there)
        self.decoder = _session(
            d / ("viseme_loop.onnx" if self.decoder_mode == "loop" else "viseme_step.onnx"), threads
        )
        self.generic = self._load_motion(d)
        from imitator.face.topology import Topology

        self.topology = Topology.load(d / "topology.npz")
        # slot -> ((directory, version, file stats), motion): see motion_for
        self._profiles: OrderedDict[str, tuple[tuple, _Motion]] = OrderedDict()
        self._profile_cache_size = int(profile_cache_size)
        self._lock = threading.Lock()

    @property
    def streams(self) -> bool:
        """Whether this model can stream (runtime/streaming.py needs the Whisper front end)."""
        return self.frontend_kind == "whisper_mel"

    def whisper_stream(self):
        """The streaming step of the frozen Whisper encoder (runtime/whisper_stream.py), loaded on first use:
        only streams need it."""
        with self._lock:
            if self._whisper_stream is None:
                path = self.model_dir / "whisper_stream.onnx"
                self._whisper_stream = _whisper_session(path, self.threads, ModelFileMissing)
            return self._whisper_stream

    def whisper_stream_batch(self):
        """The streaming step for a batch of streams (whisper_stream_batch.onnx, runtime/stream_batch.py), loaded
        on first use; None where set-up has not written it (then each stream's step runs alone)."""
        with self._lock:
            if self._whisper_batch is None:
                path = self.model_dir / "whisper_stream_batch.onnx"
                there = path.exists()
                self._whisper_batch = _whisper_session(path, self.threads, ModelFileMissing) if there else False
            return self._whisper_batch or None

    # -- motion decoders (generic + LRU of profiles) -----------------------------------------------
    def _load_motion(self, directory: Path) -> _Motion:
        directory = Path(directory)
        onnx_path, basis_path = directory / MOTION_FILE, directory / BASIS_FILE
        for p in (onnx_path, basis_path):
            if not p.exists():
                raise FileNotFoundError(f"{p} not found (profile not exported? run export_profile)")
        key = _file_stats(directory)
        prof = Profile.load(directory)
        return _Motion(
            _session(onnx_path, self.threads), prof.basis, prof.bias, prof.template, key, base=prof.template + prof.bias
        )

    def motion_for(self, profile_dir: ProfileRef) -> _Motion:
        """The profile's motion decoder, from the LRU cache when nothing about its version changed. The cache key is
        (directory, version, the files' mtimes and sizes); the version is None for a plain directory."""
        if profile_dir is None:
            return self.generic
        path = str(Path(profile_dir).resolve())
        slot: str
        version: int | None
        if isinstance(profile_dir, VersionedProfile):
            slot, version = f"profile:{profile_dir.profile_id}", profile_dir.version
        else:
            slot, version = path, None
        with self._lock:
            hit = self._profiles.get(slot)
            if hit is not None:
                ident, m = hit
                if ident == (path, version, _file_stats(Path(path))):
                    self._profiles.move_to_end(slot)
                    return m
        m = self._load_motion(Path(path))
        with self._lock:
            self._profiles[slot] = ((path, version, m.key), m)  # replaces this profile's older version
            self._profiles.move_to_end(slot)
            while len(self._profiles) > self._profile_cache_size:
                self._profiles.popitem(last=False)
        return m

    def evict_profile(self, profile_dir: Path | VersionedProfile) -> None:
        """Drop a profile's cached decoder (it was deleted): by its slot, or by its directory."""
        path = str(Path(profile_dir).resolve())
        with self._lock:
            for slot in [
                s
                for s, (ident, _) in self._profiles.items()
                if s == path
                or ident[0] == path
                or (isinstance(profile_dir, VersionedProfile) and s == f"profile:{profile_dir.profile_id}")
            ]:
                del self._profiles[slot]

    def cached_profiles(self) -> dict:
        """slot -> (directory, version) of the cached profile decoders (for tests and diagnostics)."""
        with self._lock:
            return {s: ident[:2] for s, (ident, _) in self._profiles.items()}

    # -- stages ----------------------------------------------------------------------------------
    def logmel(self, audio: np.ndarray) -> np.ndarray:
        """(S,) -> un-normalised log-mel (n_mels, N), N = S//hop + 1, computed in exact chunks."""
        S = audio.shape[0]
        N = S // self.hop + 1
        half = self.n_fft // 2
        ctx = -(-half // self.hop)  # context in whole hops (>= n_fft/2 samples)
        assert self.frontend is not None, "logmel needs the logmel front end (frontend_kind 'logmel')"
        out = None
        for n0 in range(0, N, self.mel_chunk_frames):
            n1 = min(N, n0 + self.mel_chunk_frames)
            a = (n0 - ctx) * self.hop  # first sample fed (may be < 0: zero padding)
            b = (n1 - 1 + ctx) * self.hop + 1  # one past the last sample fed
            seg = np.zeros(b - a, np.float32)
            lo, hi = max(a, 0), min(b, S)
            if hi > lo:
                seg[lo - a : hi - a] = audio[lo:hi]
            mel = self.frontend.run(None, {"audio": seg[None]})[0][0]  # frames centred at a + j*hop
            part = mel[:, ctx : ctx + (n1 - n0)]
            if out is None:
                out = np.empty((part.shape[0], N), np.float32)
            out[:, n0:n1] = part
        assert out is not None  # N >= 1: the loop ran
        return out

    @staticmethod
    def normalise(mel: np.ndarray) -> np.ndarray:
        mean = mel.mean(axis=1, keepdims=True, dtype=np.float64)
        std = mel.std(axis=1, keepdims=True, ddof=1 if mel.shape[1] > 1 else 0, dtype=np.float64)
        return ((mel - mean) / (std + 1e-3)).astype(np.float32)

    def encoder_input(self, audio: np.ndarray) -> tuple[np.ndarray, int]:
        """The encoder's input for the whole clip, normalised as the model normalises a clip, and the
        number of source frames its positions index (mel frames, or Whisper's 50 Hz frames)."""
        if self.frontend_kind == "whisper_mel":
            from .whisper_mel import log_mel

            mel = log_mel(audio)  # floored at the whole clip's maximum
            return mel, -(-mel.shape[1] // 2)
        mel = self.normalise(self.logmel(audio))
        return mel, mel.shape[1]

    def encode(self, mel: np.ndarray, positions: np.ndarray, f0: int, f1: int) -> np.ndarray:
        """Audio features for motion frames [f0,f1) (global indices) with context; (f1-f0, 64)."""
        T = positions.shape[0]
        c0, c1 = max(0, f0 - self.context_frames), min(T, f1 + self.context_frames)
        pos = positions[c0:c1]
        k = self.mel_per_source
        n_source = -(-mel.shape[1] // k)
        margin = 16  # source frames beyond the sampled range (conv receptive field)
        m0 = max(0, int(np.floor(pos[0])) - margin)
        m1 = min(n_source, int(np.ceil(pos[-1])) + margin + 2)
        if c0 == 0 and c1 == T:
            m0, m1 = 0, n_source  # whole clip: exactly the torch computation
        if self.max_source_frames and m1 - m0 > self.max_source_frames:
            raise ValueError(
                f"encoder window of {m1 - m0} source frames exceeds the model's {self.max_source_frames}: "
                "use a smaller encoder_window_frames / context_frames"
            )
        x = mel[:, m0 * k : m1 * k]
        rel = (pos - np.float32(m0)).astype(np.float32)
        source = self.whisper_features(x) if self.whisper is not None else np.ascontiguousarray(x[None])
        feats, probs = self.audio_features(source, rel)
        if probs is None:  # older exports: no phone head
            probs = np.zeros((feats.shape[0], 0), np.float32)
        return np.concatenate([feats, probs], axis=1)[f0 - c0 : f1 - c0]

    def encoder_windows(self, T: int) -> list[tuple[int, int]]:
        W, overlap = self.encoder_window_frames, self.encoder_overlap_frames
        if T <= W:
            return [(0, T)]
        out, s = [], 0
        while True:
            e = min(T, s + W)
            out.append((s, e))
            if e == T:
                return out
            s = e - overlap

    def encode_all(
        self, mel: np.ndarray, positions: np.ndarray, progress: Progress | None = None
    ) -> tuple[np.ndarray, list[tuple[int, int]]]:
        """(T, 64 + n_phones): features and the phone head's probabilities, windows with context,
        raised-cosine crossfade over the overlaps."""
        T = positions.shape[0]
        feats: np.ndarray | None = None  # sized by the first window's width
        wins = self.encoder_windows(T)
        overlap = self.encoder_overlap_frames
        ramp = (0.5 - 0.5 * np.cos(np.pi * (np.arange(overlap) + 0.5) / overlap)).astype(np.float32)[:, None]
        for s, e in wins:
            f = self.encode(mel, positions, s, e)
            if progress is not None:
                progress("encoder", e / T)
            if feats is None:  # the first window
                feats = np.empty((T, f.shape[1]), np.float32)
                feats[s:e] = f
            else:
                feats[s : s + overlap] = (1 - ramp) * feats[s : s + overlap] + ramp * f[:overlap]
                feats[s + overlap : e] = f[overlap:]
        assert feats is not None  # T >= 1: at least one window
        return feats, wins

    def decode_visemes(self, feats: np.ndarray, progress: Progress | None = None) -> np.ndarray:
        """(T,64) audio features -> (T,64) visemes, from the start token, in chunks of
        `decoder_chunk_frames` with the rolling cache trimmed between chunks."""
        T = feats.shape[0]
        out = np.empty((T, self.d), np.float32)
        state = self.new_decoder_state()
        C = self.decoder_chunk_frames
        for c0 in range(0, T, C):
            c1 = min(T, c0 + C)
            out[c0:c1] = self.decode_step(state, feats[c0:c1], c0)
            if progress is not None:
                progress("decoder", c1 / T)
        return out

    def run_motion(
        self, motion: _Motion, vis: np.ndarray, progress: Progress | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(T,64) visemes -> coefficients (T,K) and vertices (T,V,3) of one motion decoder, in chunks."""
        T = vis.shape[0]
        weights = np.empty((T, motion.basis.shape[0]), np.float32)
        vertices = np.empty((T, motion.template.shape[0], 3), np.float32)
        for c0 in range(0, T, self.motion_chunk_frames):
            c1 = min(T, c0 + self.motion_chunk_frames)
            coef, verts = motion.session.run(None, {"visemes": np.ascontiguousarray(vis[None, c0:c1])})
            weights[c0:c1], vertices[c0:c1] = coef[0], verts[0]
            if progress is not None:
                progress("motion", c1 / T)
        return weights, vertices

    def generic_style_for(self, motion: _Motion, vis: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """For a profile's motion: the generic style's (vertices, template) on the same visemes, whose closures the
        profile closes too (runtime/guide.py); None for the generic style itself."""
        if motion is self.generic:
            return None
        return self.run_motion(self.generic, vis)[1], self.generic.template

    # -- the steps both paths share (animate below, runtime/streaming.py's blocks) -------------------
    # Not the public interface (runtime/inference.py is): each is one model call, or one rule, that the
    # offline clip and a stream's block must apply identically.
    def whisper_features(self, mel: np.ndarray) -> np.ndarray:
        """The frozen Whisper encoder: normalised log-mel (n_mels, M) -> (1, ceil(M/2), d_whisper)."""
        assert self.whisper is not None, "a model on the Whisper front end"
        return self.whisper.run(None, {"mel": np.ascontiguousarray(mel[None])})[0]

    def audio_features(self, source: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The audio encoder at `positions` (source frames, relative to `source`'s first): source is Whisper's
        output (1,n,d_whisper) or normalised log-mel (1,n_mels,n). -> features (T,64) and the phone head's
        probabilities (T,P), None for exports without the head."""
        key = "whisper" if self.frontend_kind == "whisper_mel" else "mel"
        outs = self.encoder.run(None, {key: source, "positions": positions})
        return outs[0][0], (outs[1][0] if len(outs) > 1 else None)

    def new_decoder_state(self) -> DecoderState:
        """The viseme decoder before the first frame: the start token and an empty cache."""
        k = np.zeros((1, self.heads, 0, self.head_dim), np.float32)
        return DecoderState(prev=np.zeros((1, self.d), np.float32), k=k, v=k.copy())

    def decode_step(self, state: DecoderState, feats: np.ndarray, start: int) -> np.ndarray:
        """Visemes (n,d) of frames [start, start+n) from their features (n,>=d), continuing `state` (updated in
        place; its cache trimmed to the rolling window afterwards, so chunks and blocks follow the same rule)."""
        audio = np.ascontiguousarray(feats[None, :, : self.d], np.float32)
        if self.decoder_mode == "loop":
            vis, state.prev, k, v = self.decoder.run(
                None,
                {
                    "audio": audio,
                    "prev": state.prev,
                    "k_cache": state.k,
                    "v_cache": state.v,
                    "start": np.array(start, np.int64),
                },
            )
            out = vis[0]
        else:
            out = np.empty((audio.shape[1], self.d), np.float32)
            p, k, v = state.prev, state.k, state.v
            for i in range(audio.shape[1]):
                p, k, v = self.decoder.run(
                    None,
                    {
                        "prev": p,
                        "audio_t": audio[0, i : i + 1],
                        "t": np.array(start + i, np.float32),
                        "k_cache": k,
                        "v_cache": v,
                    },
                )
                out[i] = p[0]
            state.prev = p
        state.k, state.v = self._trim(k, v)
        return out

    def _trim(self, k: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rolling cache: keep the first `cache_sink` positions and the most recent ones, N in all."""
        N, sink = self.max_cache_frames, self.cache_sink
        L = k.shape[2]
        if L <= N:
            return k, v
        keep = np.r_[0:sink, L - (N - sink) : L]
        return np.ascontiguousarray(k[:, :, keep]), np.ascontiguousarray(v[:, :, keep])

    def compose(
        self,
        motion: _Motion,
        weights: np.ndarray,
        vertices: np.ndarray,
        visemes: np.ndarray,
        phone_probs: np.ndarray | None,
        info: dict | None = None,
    ) -> Animation:
        """The Animation of these frames in `motion`'s style, with the heard bilabials closed (and, for a profile,
        the generic style's closures) when `close_heard_bilabials` is on (runtime/guide.py)."""
        topo = self.topology
        base = motion.base if motion.base is not None else motion.template + motion.bias
        anim = Animation(
            vertices=vertices,
            weights=weights,
            basis=motion.basis,
            base=base,
            template=motion.template,
            faces=topo.faces,
            inner_lip_pair=topo.inner_lip_pair,
            fps=self.fps,
            phone_probs=phone_probs,
            phone_names=tuple(self.meta.get("phones", ())),
            info=info if info is not None else {},
        )
        if self.close_heard_bilabials:
            # a profile also closes wherever the generic style does (runtime/guide.py: closures are content)
            generic = self.generic_style_for(motion, visemes)
            if anim.phone_probs is not None or generic is not None:
                from .guide import close_heard_bilabials

                anim = close_heard_bilabials(anim, topo.lip_vertices, generic=generic)
        return anim

    def streaming_encoder(self, cache_frames: int) -> StreamingWhisper:
        """A stream's incremental Whisper encoder (runtime/whisper_stream.py) keeping `cache_frames` source frames
        of keys/values."""
        from .whisper_stream import StreamingWhisper

        return StreamingWhisper(
            self.whisper_stream(),
            n_ctx=int(self.max_source_frames or 1500),
            max_cache=cache_frames,
            rebase_keep=cache_frames // 2,
        )

    # -- main entry ------------------------------------------------------------------------------
    def animate(self, audio: np.ndarray, profile_dir: ProfileRef = None, progress: Progress | None = None) -> Animation:
        """audio: float32 mono 16 kHz (see runtime.audio.decode_audio). Any length.
        progress: optional callable(stage, fraction) with stage "encoder" | "decoder" | "motion"."""
        t_start = time.perf_counter()
        audio = np.ascontiguousarray(np.asarray(audio, np.float32).reshape(-1))
        if audio.shape[0] == 0:
            raise ValueError("empty audio")
        if not np.all(np.isfinite(audio)):
            raise ValueError("audio contains NaN or infinite samples")
        motion = self.motion_for(profile_dir)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        mel, n_source = self.encoder_input(audio)
        T = num_frames_for(audio.shape[0], self.sample_rate, self.fps)
        positions = mel_positions(n_source, T, self.meta.get("mel_grid"))
        t1 = time.perf_counter()
        encoded, wins = self.encode_all(mel, positions, progress)
        del mel
        feats, phone_probs = np.ascontiguousarray(encoded[:, : self.d]), encoded[:, self.d :]
        t2 = time.perf_counter()
        vis = self.decode_visemes(feats, progress)
        t3 = time.perf_counter()
        weights, vertices = self.run_motion(motion, vis, progress)
        t4 = time.perf_counter()
        timings.update(
            frontend_ms=(t1 - t0) * 1e3,
            encoder_ms=(t2 - t1) * 1e3,
            decoder_ms=(t3 - t2) * 1e3,
            motion_ms=(t4 - t3) * 1e3,
        )
        anim = self.compose(
            motion,
            weights,
            vertices,
            vis,
            phone_probs if phone_probs.shape[1] else None,
            info={
                "timings": timings,
                "encoder_windows": wins,
                "frames": T,
                "exact": len(wins) == 1 and T <= self.max_cache_frames,
                "model_version": self.meta.get("model_version"),
                "profile": None if profile_dir is None else str(profile_dir),
                "decoder_mode": self.decoder_mode,
            },
        )
        timings["total_ms"] = (time.perf_counter() - t_start) * 1e3
        return anim
