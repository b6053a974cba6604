"""The on-disk corpus format. This is a contract: synth writes it, the VOCASET converter
writes it, labelling/training/benchmarks read it.

    CORPUS/manifest.json     {"fps": 30, "topology": name, "sample_rate": 16000,
                              "speakers": [{"id", "voice", "split", "style"?}], "synthetic": bool}
    CORPUS/topology.npz      template (V,3) m, faces (F,3) int32, lip_vertices (L,) int32, inner_lip_pair [up, low]
    CORPUS/<spk>/<seq>.wav   16 kHz mono
    CORPUS/<spk>/<seq>.npz   vertices (T,V,3) float32 m @30fps, template (V,3), phones (N,) str ARPAbet,
                             phone_times (N,2) s, text, voice (synthetic: Voice.id), timing (phone-time source)
    CORPUS/<spk>/<seq>.labels.npz   (written by `imitator label`) weights (T,) float32, closure_frames (K,) int32
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import soundfile as sf

from imitator.constants import FPS, SAMPLE_RATE  # noqa: F401  (part of the format's contract)
from imitator.face.topology import Topology


@dataclass
class SpeakerInfo:
    id: str
    voice: str
    split: str  # "train" | "val" | "test"
    extra: dict = field(default_factory=dict)


@dataclass
class Manifest:
    fps: int
    topology: str
    speakers: list[SpeakerInfo]
    sample_rate: int = SAMPLE_RATE
    synthetic: bool = True
    extra: dict = field(default_factory=dict)

    def speakers_in(self, split: str) -> list[SpeakerInfo]:
        return [s for s in self.speakers if s.split == split]

    def to_json(self) -> dict:
        return {
            "fps": self.fps,
            "topology": self.topology,
            "sample_rate": self.sample_rate,
            "synthetic": self.synthetic,
            "speakers": [{"id": s.id, "voice": s.voice, "split": s.split, **s.extra} for s in self.speakers],
            **self.extra,
        }

    @classmethod
    def from_json(cls, d: dict) -> Manifest:
        known = {"fps", "topology", "sample_rate", "synthetic", "speakers"}
        speakers = [
            SpeakerInfo(
                id=s["id"],
                voice=s.get("voice", ""),
                split=s["split"],
                extra={k: v for k, v in s.items() if k not in ("id", "voice", "split")},
            )
            for s in d["speakers"]
        ]
        return cls(
            fps=int(d["fps"]),
            topology=d["topology"],
            speakers=speakers,
            sample_rate=int(d.get("sample_rate", SAMPLE_RATE)),
            synthetic=bool(d.get("synthetic", True)),
            extra={k: v for k, v in d.items() if k not in known},
        )


@dataclass
class Sequence:
    speaker: str
    name: str
    vertices: np.ndarray  # (T,V,3) float32 metres
    template: np.ndarray  # (V,3)
    audio: np.ndarray  # (S,) float32 16 kHz
    phones: np.ndarray  # (N,) str
    phone_times: np.ndarray  # (N,2) seconds
    text: str
    lip_weights: np.ndarray | None = None  # (T,)
    closure_frames: np.ndarray | None = None  # (K,)
    voice: str = ""  # the synthesiser voice id (Voice.id), for synthetic corpora
    timing: str = ""  # where phone_times come from (tts.voice.Utterance.timing)

    @property
    def num_frames(self) -> int:
        return int(self.vertices.shape[0])


def _atomic_write_npz(path: Path, **arrays) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def write_manifest(root: Path, manifest: Manifest) -> None:
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest.to_json(), indent=2))
    tmp.replace(root / "manifest.json")


def read_manifest(root: Path) -> Manifest:
    path = Path(root) / "manifest.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: is {root} a corpus directory?")
    return Manifest.from_json(json.loads(path.read_text()))


def write_topology(root: Path, topo: Topology) -> None:
    root.mkdir(parents=True, exist_ok=True)
    topo.save(root / "topology.npz")


def read_topology(root: Path) -> Topology:
    return Topology.load(Path(root) / "topology.npz")


def write_sequence(root: Path, seq: Sequence) -> None:
    d = Path(root) / seq.speaker
    d.mkdir(parents=True, exist_ok=True)
    wav_tmp = d / f"{seq.name}.tmp.wav"
    sf.write(wav_tmp, seq.audio.astype(np.float32), SAMPLE_RATE, subtype="PCM_16")
    wav_tmp.replace(d / f"{seq.name}.wav")
    _atomic_write_npz(
        d / f"{seq.name}.npz",
        vertices=seq.vertices.astype(np.float32),
        template=seq.template.astype(np.float32),
        phones=np.asarray(seq.phones, dtype=str),
        phone_times=np.asarray(seq.phone_times, dtype=np.float64).reshape(-1, 2),
        text=np.array(seq.text),
        voice=np.array(seq.voice),
        timing=np.array(seq.timing),
    )


def write_labels(root: Path, speaker: str, name: str, weights: np.ndarray, closure_frames: np.ndarray, **extra) -> None:
    _atomic_write_npz(
        Path(root) / speaker / f"{name}.labels.npz",
        weights=weights.astype(np.float32),
        closure_frames=np.asarray(closure_frames, dtype=np.int32),
        **extra,
    )


def sequence_names(root: Path, speaker: str) -> list[str]:
    d = Path(root) / speaker
    return sorted(p.stem for p in d.glob("*.npz") if not p.name.endswith(".labels.npz") and ".tmp" not in p.name)


def read_sequence(root: Path, speaker: str, name: str, load_audio: bool = True) -> Sequence:
    d = Path(root) / speaker
    with np.load(d / f"{name}.npz", allow_pickle=False) as z:
        vertices, template = z["vertices"], z["template"]
        phones = z["phones"] if "phones" in z else np.zeros(0, dtype=str)
        phone_times = z["phone_times"] if "phone_times" in z else np.zeros((0, 2))
        text = str(z["text"]) if "text" in z else ""
        voice = str(z["voice"]) if "voice" in z else ""
        timing = str(z["timing"]) if "timing" in z else ""
    audio = np.zeros(0, np.float32)
    if load_audio:
        audio, sr = sf.read(d / f"{name}.wav", dtype="float32", always_2d=False)
        if sr != SAMPLE_RATE:
            raise ValueError(f"{d / name}.wav is {sr} Hz; the corpus format requires {SAMPLE_RATE} Hz")
    weights = closure = None
    lab = d / f"{name}.labels.npz"
    if lab.exists():
        with np.load(lab, allow_pickle=False) as z:
            weights, closure = z["weights"], z["closure_frames"]
    return Sequence(
        speaker=speaker,
        name=name,
        vertices=vertices,
        template=template,
        audio=audio,
        phones=phones,
        phone_times=phone_times,
        text=text,
        lip_weights=weights,
        closure_frames=closure,
        voice=voice,
        timing=timing,
    )


def iter_sequences(root: Path, split: str | None = None, load_audio: bool = True) -> Iterator[Sequence]:
    manifest = read_manifest(root)
    for spk in manifest.speakers:
        if split is None or spk.split == split:
            for name in sequence_names(root, spk.id):
                yield read_sequence(root, spk.id, name, load_audio=load_audio)
