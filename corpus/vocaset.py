"""VOCASET reader and converter to our corpus format (``corpus/format.py``).

VOCASET is licensed: users bring their own copy. Two on-disk layouts are understood:

raw (as distributed)::

    SRC/data_verts.npy          (N, 5023, 3) float, 60 fps, metres (memory-mapped, never fully loaded)
    SRC/raw_audio_fixed.pkl     subject -> sentence -> {"audio": array, "sample_rate": int}
    SRC/subj_seq_to_idx.pkl     subject -> sentence -> {frame: row of data_verts}
    SRC/templates.pkl           subject -> (5023, 3)

processed (FaceFormer-style)::

    SRC/vertices_npy/<subject>_<sentence>.npy   (T, 15069) or (T, 5023, 3), 60 fps
    SRC/wav/<subject>_<sentence>.wav
    SRC/templates.pkl

Conversion: 60 -> 30 fps by taking every second frame (frames 0, 2, 4, ...), audio to float32
mono 16 kHz (polyphase resampling), the standard split (train subjects in their one-hot order
with sentences 1-40; val and test subjects with sentences 21-40; other subjects/sentences are
skipped), written with ``synthetic=False``.

Security: the pickles read here are the dataset's own files on the user's disk, loaded with a
restricted unpickler that only reconstructs numpy arrays/scalars/dtypes and basic containers.
Uploads to the service are never unpickled.
"""

from __future__ import annotations

import io
import pickle
import re
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from imitator.corpus.format import (
    FPS,
    SAMPLE_RATE,
    Manifest,
    Sequence,
    SpeakerInfo,
    write_manifest,
    write_sequence,
    write_topology,
)
from imitator.face.topology import Topology

VOCASET_FPS = 60
NUM_VERTICES = 5023

TRAIN_SUBJECTS = [  # one-hot order
    "FaceTalk_170728_03272_TA",
    "FaceTalk_170904_00128_TA",
    "FaceTalk_170725_00137_TA",
    "FaceTalk_170915_00223_TA",
    "FaceTalk_170811_03274_TA",
    "FaceTalk_170913_03279_TA",
    "FaceTalk_170904_03276_TA",
    "FaceTalk_170912_03278_TA",
]
VAL_SUBJECTS = ["FaceTalk_170811_03275_TA", "FaceTalk_170908_03277_TA"]
TEST_SUBJECTS = ["FaceTalk_170809_00138_TA", "FaceTalk_170731_00024_TA"]
SPLIT_SENTENCES = {"train": range(1, 41), "val": range(21, 41), "test": range(21, 41)}


# ----------------------------------------------------------------------------- safe pickles


class _RestrictedUnpickler(pickle.Unpickler):
    """Reconstructs only numpy arrays / scalars / dtypes and plain Python containers and scalars."""

    _NUMPY = {("multiarray", "_reconstruct"), ("multiarray", "scalar"), ("numeric", "_frombuffer")}
    _BUILTINS = {
        "dict",
        "list",
        "tuple",
        "set",
        "frozenset",
        "int",
        "float",
        "complex",
        "str",
        "bytes",
        "bytearray",
        "bool",
        "slice",
        "range",
    }

    def find_class(self, module: str, name: str):
        if module in ("numpy", "numpy.core.multiarray", "numpy._core.multiarray") and name in ("ndarray", "dtype"):
            return getattr(np, name)
        if (
            module.startswith(("numpy.core.", "numpy._core."))
            and module.count(".") == 2
            and (module.rsplit(".", 1)[1], name) in self._NUMPY
        ):
            import importlib

            try:
                mod = importlib.import_module(module)
            except ImportError:  # a numpy-2 pickle read by numpy 1.x, or the reverse
                alt = (
                    module.replace("numpy._core.", "numpy.core.")
                    if "._core." in module
                    else module.replace("numpy.core.", "numpy._core.")
                )
                mod = importlib.import_module(alt)
            return getattr(mod, name)
        if module in ("builtins", "__builtin__") and name in self._BUILTINS:
            import builtins

            return getattr(builtins, name)
        if module == "_codecs" and name == "encode":  # protocol-2 pickles of bytes: encode(str, 'latin1')
            import _codecs

            return _codecs.encode
        if module == "collections" and name == "OrderedDict":
            import collections

            return collections.OrderedDict
        raise pickle.UnpicklingError(f"refusing to unpickle {module}.{name} (only numpy arrays and basic types)")


def safe_load_pickle(path: Path):
    """Load one of the dataset's own pickles (VOCASET / FLAME_masks.pkl), never an upload.

    ``encoding='latin1'`` reads the original Python-2 pickles; Python-3 pickles load unchanged.
    """
    data = Path(path).read_bytes()
    return _RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()


# ----------------------------------------------------------------------------- helpers


def _key(subject: str) -> str:
    """'FaceTalk_170728_03272_TA' -> '170728_03272' (tolerant subject matching)."""
    m = re.search(r"\d{6}_\d{5}", subject)
    return m.group(0) if m else subject


def standard_split() -> dict[str, str]:
    """subject -> 'train' | 'val' | 'test' (train in one-hot order)."""
    out = {s: "train" for s in TRAIN_SUBJECTS}
    out.update({s: "val" for s in VAL_SUBJECTS})
    out.update({s: "test" for s in TEST_SUBJECTS})
    return out


def split_of(subject: str) -> str | None:
    k = _key(subject)
    for s, sp in standard_split().items():
        if _key(s) == k:
            return sp
    return None


def sentence_number(sentence: str) -> int | None:
    m = re.search(r"(\d+)\s*$", str(sentence))
    return int(m.group(1)) if m else None


def in_standard_split(subject: str, sentence: str) -> bool:
    sp, n = split_of(subject), sentence_number(sentence)
    return sp is not None and n is not None and n in SPLIT_SENTENCES[sp]


def resample_audio(audio: np.ndarray, sample_rate: int, target: int = SAMPLE_RATE) -> np.ndarray:
    """Any int/float, mono/stereo array -> float32 mono at ``target`` Hz (polyphase)."""
    a = np.asarray(audio)
    if np.issubdtype(a.dtype, np.integer):
        a = a.astype(np.float32) / float(np.iinfo(a.dtype).max + 1)
    a = a.astype(np.float32)
    if a.ndim == 2:
        a = a.mean(axis=1 if a.shape[1] <= 8 else 0)
    a = a.reshape(-1)
    if int(sample_rate) != target:
        from scipy.signal import resample_poly

        fr = Fraction(target, int(sample_rate)).limit_denominator(1000)
        a = resample_poly(a, fr.numerator, fr.denominator).astype(np.float32)
    return a


def to_30fps(vertices: np.ndarray, src_fps: int = VOCASET_FPS) -> np.ndarray:
    """(T, V*3) or (T, V, 3) at ``src_fps`` -> (T', V, 3) float32 at 30 fps (every (src_fps/30)-th frame)."""
    v = np.asarray(vertices)
    if v.ndim == 2:
        v = v.reshape(v.shape[0], -1, 3)
    step = int(round(src_fps / FPS))
    if step < 1 or abs(src_fps / FPS - step) > 1e-6:
        raise ValueError(f"cannot downsample {src_fps} fps to {FPS} fps by frame dropping")
    return np.ascontiguousarray(v[::step], dtype=np.float32)


@dataclass
class VocasetClip:
    subject: str
    sentence: str
    vertices: np.ndarray  # (T, V, 3) float32 m, 30 fps
    audio: np.ndarray  # float32 mono 16 kHz
    template: np.ndarray  # (V, 3)


def detect_format(src: Path) -> str:
    src = Path(src)
    if (src / "data_verts.npy").exists():
        return "raw"
    if (src / "vertices_npy").is_dir():
        return "processed"
    raise FileNotFoundError(f"{src}: neither raw VOCASET (data_verts.npy) nor processed (vertices_npy/) layout")


def load_templates(src: Path) -> dict[str, np.ndarray]:
    t = safe_load_pickle(Path(src) / "templates.pkl")
    return {str(k): np.asarray(v, dtype=np.float32).reshape(-1, 3) for k, v in t.items()}


def list_clips(src: Path, standard_only: bool = True) -> list[tuple[str, str]]:
    """(subject, sentence) pairs present in SRC (only the standard split's by default), sorted."""
    src = Path(src)
    fmt = detect_format(src)
    pairs = []
    if fmt == "raw":
        idx = safe_load_pickle(src / "subj_seq_to_idx.pkl")
        pairs = [(str(s), str(q)) for s, seqs in idx.items() for q in seqs]
    else:
        for p in (src / "vertices_npy").glob("*.npy"):
            m = re.match(r"(.+?)_(sentence\d+)$", p.stem)
            if m:
                pairs.append((m.group(1), m.group(2)))
    if standard_only:
        pairs = [p for p in pairs if in_standard_split(*p)]
    return sorted(set(pairs))


def iter_vocaset(src: Path, standard_only: bool = True, src_fps: int = VOCASET_FPS) -> Iterator[VocasetClip]:
    """Yield every clip at 30 fps / 16 kHz (raw or processed layout)."""
    src = Path(src)
    fmt = detect_format(src)
    templates = load_templates(src)
    tmpl = {_key(k): v for k, v in templates.items()}
    pairs = list_clips(src, standard_only)
    if fmt == "raw":
        verts = np.load(src / "data_verts.npy", mmap_mode="r")
        audio = safe_load_pickle(src / "raw_audio_fixed.pkl")
        idx = safe_load_pickle(src / "subj_seq_to_idx.pkl")
        for subj, sent in pairs:
            frames = idx[subj][sent]
            rows = np.asarray([frames[k] for k in sorted(frames)], dtype=np.int64)
            a = audio.get(subj, {}).get(sent) if isinstance(audio.get(subj), dict) else None
            if a is None:
                continue
            yield VocasetClip(
                subj,
                sent,
                to_30fps(verts[rows], src_fps),
                resample_audio(a["audio"], int(a["sample_rate"])),
                tmpl[_key(subj)],
            )
    else:
        import soundfile as sf

        for subj, sent in pairs:
            wav = src / "wav" / f"{subj}_{sent}.wav"
            if not wav.exists():
                continue
            a, sr = sf.read(wav, dtype="float32", always_2d=False)
            v = np.load(src / "vertices_npy" / f"{subj}_{sent}.npy", allow_pickle=False)
            yield VocasetClip(subj, sent, to_30fps(v, src_fps), resample_audio(a, sr), tmpl[_key(subj)])


# ----------------------------------------------------------------------------- topology


def read_faces(mesh_path: Path | None) -> np.ndarray:
    """Triangles from an .obj (1-based 'f' lines, polygons fanned) or an .npz/.npy with 'faces'/'f'."""
    if mesh_path is None:
        return np.zeros((0, 3), np.int32)
    p = Path(mesh_path)
    if p.suffix.lower() == ".obj":
        tris = []
        for line in p.read_text(errors="replace").splitlines():
            if line.startswith("f "):
                idx = [int(tok.split("/")[0]) - 1 for tok in line.split()[1:]]
                tris += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
        return np.asarray(tris, dtype=np.int32).reshape(-1, 3)
    if p.suffix.lower() == ".npz":
        with np.load(p, allow_pickle=False) as z:
            return np.asarray(z["faces"] if "faces" in z else z["f"], dtype=np.int32).reshape(-1, 3)
    if p.suffix.lower() == ".npy":
        return np.asarray(np.load(p, allow_pickle=False), dtype=np.int32).reshape(-1, 3)
    raise ValueError(f"unsupported mesh file {p} (use .obj, .npz or .npy)")


def read_lip_mask(lip_mask_path: Path | None, num_vertices: int) -> np.ndarray | None:
    """FLAME_masks.pkl['lips'] -> sorted unique int32 indices (None if no path)."""
    if lip_mask_path is None:
        return None
    masks = safe_load_pickle(Path(lip_mask_path))
    lips = np.unique(np.asarray(masks["lips"]).astype(np.int64).reshape(-1))
    if lips.size == 0 or lips.min() < 0 or lips.max() >= num_vertices:
        raise ValueError(f"{lip_mask_path}: lips mask out of range for {num_vertices} vertices")
    return lips.astype(np.int32)


def default_lip_vertices(template: np.ndarray) -> np.ndarray:
    """Fallback lip region without FLAME_masks.pkl (a heuristic box, NOT FLAME's mask; use the mask for benchmarks).

    Vertices between 20% and 45% of the template's height, within 28 mm of the midline and within 25 mm of
    the frontmost point.
    """
    t = np.asarray(template, dtype=np.float64)
    y0, y1 = np.percentile(t[:, 1], [2, 98])
    h = y1 - y0
    front = t[:, 2].max()
    sel = (
        (t[:, 1] > y0 + 0.20 * h)
        & (t[:, 1] < y0 + 0.45 * h)
        & (np.abs(t[:, 0] - np.median(t[:, 0])) < 0.028)
        & (t[:, 2] > front - 0.025)
    )
    idx = np.flatnonzero(sel)
    return (idx if idx.size >= 2 else np.arange(min(2, t.shape[0]))).astype(np.int32)


def guess_inner_lip_pair(template: np.ndarray, lip_vertices: np.ndarray) -> np.ndarray:
    """Heuristic [upper, lower] inner-lip midpoints: midline lip vertices just above / below the mouth-corner level.

    Mouth corners = the lip vertices of min / max x; midline = lip vertices nearest the corners' mean x.
    Pass ``inner_lip_pair`` explicitly to ``convert_vocaset`` when the indices are known.
    """
    t = np.asarray(template, dtype=np.float64)
    lips = np.asarray(lip_vertices, dtype=np.int64)
    p = t[lips]
    right, left = lips[np.argmin(p[:, 0])], lips[np.argmax(p[:, 0])]
    cx = 0.5 * (t[right, 0] + t[left, 0])
    cy = 0.5 * (t[right, 1] + t[left, 1])
    dx = np.abs(p[:, 0] - cx)
    mid = np.argsort(dx)[: max(4, int(0.1 * lips.size))]
    up = [i for i in mid if p[i, 1] >= cy]
    lo = [i for i in mid if p[i, 1] < cy]
    if not up or not lo:  # degenerate: split the midline set by y
        order = mid[np.argsort(p[mid, 1])]
        lo, up = list(order[: len(order) // 2]), list(order[len(order) // 2 :])
    u = min(up, key=lambda i: (p[i, 1] - cy, dx[i]))
    low = min(lo, key=lambda i: (cy - p[i, 1], dx[i]))
    return np.array([lips[u], lips[low]], dtype=np.int32)


def build_topology(
    template: np.ndarray, faces: np.ndarray, lip_vertices: np.ndarray | None, inner_lip_pair=None
) -> Topology:
    lips = default_lip_vertices(template) if lip_vertices is None else np.asarray(lip_vertices, np.int32)
    pair = (
        guess_inner_lip_pair(template, lips)
        if inner_lip_pair is None
        else np.asarray(inner_lip_pair, dtype=np.int32).reshape(2)
    )
    p = template[lips]
    corners = np.array([lips[np.argmin(p[:, 0])], lips[np.argmax(p[:, 0])]], dtype=np.int32)
    return Topology(
        name="flame",
        template=np.asarray(template, np.float32),
        faces=np.asarray(faces, np.int32),
        lip_vertices=lips,
        inner_lip_pair=pair,
        mouth_corners=corners,
        rigid_vertices=np.zeros(0, np.int32),
    )


# ----------------------------------------------------------------------------- conversion


def convert_vocaset(
    src: Path,
    out: Path,
    lip_mask_path: Path | None = None,
    mesh_path: Path | None = None,
    inner_lip_pair=None,
    src_fps: int = VOCASET_FPS,
    progress: bool = True,
) -> Manifest:
    """Convert VOCASET (raw or processed) at SRC into a corpus at OUT; returns the written manifest.

    topology.npz: template = mean of the split subjects' templates, faces from ``mesh_path`` (FLAME .obj)
    or an empty (0,3) array, lip_vertices from FLAME_masks.pkl['lips'] (``lip_mask_path``) or a heuristic
    box, inner_lip_pair given or guessed (``guess_inner_lip_pair``).
    """
    src, out = Path(src), Path(out)
    pairs = list_clips(src, standard_only=True)
    if not pairs:
        raise FileNotFoundError(f"{src}: no clips of the standard VOCASET split found")
    templates = load_templates(src)
    tmpl = {_key(k): v for k, v in templates.items()}
    subjects = sorted(
        {s for s, _ in pairs},
        key=lambda s: (
            ["train", "val", "test"].index(split_of(s)),
            [_key(x) for x in TRAIN_SUBJECTS + VAL_SUBJECTS + TEST_SUBJECTS].index(_key(s)),
        ),
    )
    mean_tpl = np.mean([tmpl[_key(s)] for s in subjects], axis=0).astype(np.float32)
    lips = read_lip_mask(lip_mask_path, mean_tpl.shape[0])
    topo = build_topology(mean_tpl, read_faces(mesh_path), lips, inner_lip_pair)
    write_topology(out, topo)

    speakers = []
    onehot = 0
    for s in subjects:
        sp = split_of(s)
        extra = {"dataset": "vocaset"}
        if sp == "train":
            extra["onehot"] = onehot
            onehot += 1
        speakers.append(SpeakerInfo(id=s, voice="vocaset", split=sp, extra=extra))
    manifest = Manifest(
        fps=FPS,
        topology=topo.name,
        speakers=speakers,
        synthetic=False,
        extra={"source": "vocaset", "source_fps": src_fps},
    )

    it = iter_vocaset(src, standard_only=True, src_fps=src_fps)
    n = 0
    if progress:
        from rich.progress import Progress

        with Progress() as prog:
            bar = prog.add_task("converting VOCASET", total=len(pairs))
            for clip in it:
                _write_clip(out, clip)
                n += 1
                prog.update(bar, advance=1)
    else:
        for clip in it:
            _write_clip(out, clip)
            n += 1
    manifest.extra["sequences"] = n
    write_manifest(out, manifest)  # last: a corpus with a manifest is complete
    return manifest


def _write_clip(out: Path, clip: VocasetClip) -> None:
    write_sequence(
        out,
        Sequence(
            speaker=clip.subject,
            name=clip.sentence,
            vertices=clip.vertices,
            template=clip.template,
            audio=clip.audio,
            phones=np.zeros(0, dtype=str),
            phone_times=np.zeros((0, 2)),
            text="",
        ),
    )
