"""A tiny synthetic corpus in the real on-disk format, for tests and smoke runs.

Audio is a tone whose amplitude follows a syllable-like envelope; the lower lip and jaw move
with the same envelope (speaker-specific amplitude and a speaker-specific asymmetric mode), so
there is something learnable and something style-specific. Phones/labels are derived from
the envelope (open vowel 'AA' on peaks, 'M' closures in troughs, Gaussian lip weights).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from imitator.corpus import format as cf
from imitator.face.topology import Topology

SR, FPS = 16000, 30


def fake_topology(num_vertices: int = 30, seed: int = 0) -> Topology:
    rng = np.random.default_rng(seed)
    template = (rng.standard_normal((num_vertices, 3)) * 0.03).astype(np.float32)
    faces = np.stack([np.arange(num_vertices - 2), np.arange(1, num_vertices - 1), np.arange(2, num_vertices)], 1)
    return Topology(
        name="fake",
        template=template,
        faces=faces.astype(np.int32),
        lip_vertices=np.arange(6, dtype=np.int32),
        inner_lip_pair=np.array([0, 1], np.int32),
        mouth_corners=np.array([2, 3], np.int32),
        rigid_vertices=np.arange(num_vertices - 8, num_vertices, dtype=np.int32),
    )


def _envelope(T: int, rng) -> np.ndarray:
    env = np.zeros(T)
    t = int(rng.integers(2, 5))
    while t < T - 3:
        L = min(int(rng.integers(5, 10)), T - t)
        env[t : t + L] += np.sin(np.linspace(0, np.pi, L)) * rng.uniform(0.6, 1.0)
        t += L + int(rng.integers(1, 4))
    return np.clip(env, 0, 1)


def make_sequence(speaker: str, name: str, topo: Topology, amp: float, asym: np.ndarray, seconds: float, rng):
    T = int(round(seconds * FPS))
    env = _envelope(T, rng)
    S = int(round(T * SR / FPS))
    env_s = np.interp(np.arange(S) / SR * FPS, np.arange(T), env)
    f0 = rng.uniform(120, 220)
    ts = np.arange(S) / SR
    audio = env_s * (np.sin(2 * np.pi * f0 * ts) + 0.5 * np.sin(2 * np.pi * 3 * f0 * ts))
    audio = (0.5 * audio + 0.005 * rng.standard_normal(S)).astype(np.float32)
    V = topo.num_vertices
    jaw = np.zeros((V, 3), np.float32)
    jaw[1::2, 1] = -1.0  # odd vertices (lower lip / jaw) open downwards
    jaw[0::2, 2] = 0.3
    disp = amp * env[:, None, None] * jaw[None] + (env**2)[:, None, None] * asym[None]
    verts = (topo.template[None] + 0.005 * disp).astype(np.float32)
    phones, times, t0 = ["sil"], [], 0.0
    state = "sil"
    for f in range(T):
        p = "AA" if env[f] > 0.4 else ("M" if env[f] > 0.0 else "sil")
        if p != state:
            times.append((t0, f / FPS))
            phones.append(p)
            t0, state = f / FPS, p
    times.append((t0, T / FPS))
    seq = cf.Sequence(
        speaker=speaker,
        name=name,
        vertices=verts,
        template=topo.template.copy(),
        audio=audio,
        phones=np.array(phones),
        phone_times=np.array(times),
        text="fake",
    )
    closures = [f for f in range(1, T - 1) if env[f] <= env[f - 1] and env[f] < env[f + 1] and env[f] < 0.2]
    w = np.zeros(T, np.float32)
    for c in closures:
        for d, val in ((0, 1.0), (1, 0.6065), (2, 0.1353)):
            for f in (c - d, c + d):
                if 0 <= f < T:
                    w[f] = max(w[f], val)
    return seq, w, np.array(closures, np.int32)


def make_fake_corpus(
    root: Path,
    n_train: int = 3,
    n_val: int = 1,
    n_test: int = 1,
    seqs_per_speaker: int = 3,
    num_vertices: int = 30,
    seconds: tuple[float, float] = (1.0, 2.0),
    seed: int = 0,
    labels: bool = True,
) -> Path:
    root = Path(root)
    rng = np.random.default_rng(seed)
    topo = fake_topology(num_vertices, seed)
    speakers = (
        [cf.SpeakerInfo(f"train{i}", f"fake:{i}", "train") for i in range(n_train)]
        + [cf.SpeakerInfo(f"val{i}", f"fake:v{i}", "val") for i in range(n_val)]
        + [cf.SpeakerInfo(f"test{i}", f"fake:t{i}", "test") for i in range(n_test)]
    )
    cf.write_manifest(root, cf.Manifest(fps=FPS, topology=topo.name, speakers=speakers))
    cf.write_topology(root, topo)
    for k, spk in enumerate(speakers):
        amp = 0.5 + 1.0 * k / max(1, len(speakers) - 1)
        asym = (rng.standard_normal((num_vertices, 3)) * 0.5).astype(np.float32)
        for j in range(seqs_per_speaker):
            seq, w, closures = make_sequence(spk.id, f"seq{j:02d}", topo, amp, asym, rng.uniform(*seconds), rng)
            cf.write_sequence(root, seq)
            if labels:
                cf.write_labels(root, spk.id, seq.name, w, closures)
    return root
