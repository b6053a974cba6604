"""VOCASET reader/converter on tiny fixtures in both on-disk layouts."""

import os
import pickle

import numpy as np
import pytest
import soundfile as sf

from imitator.corpus import vocaset as VS
from imitator.corpus.format import iter_sequences, read_manifest, read_sequence, read_topology, sequence_names

V = 50
N60 = 20  # frames per clip at 60 fps
SUBJECTS = [
    "FaceTalk_170904_00128_TA",
    "FaceTalk_170728_03272_TA",  # train (one-hot order is reversed)
    "FaceTalk_170811_03275_TA",
    "FaceTalk_170809_00138_TA",  # val, test
    "FaceTalk_999999_99999_TA",
]  # not in the split: skipped
SENTENCES = ["sentence01", "sentence21"]
LIPS = np.arange(10, 18)


def _template(k):
    t = np.zeros((V, 3), np.float32)
    t[:, 0] = np.linspace(-0.07, 0.07, V)
    t[:, 1] = 0.05 + 0.001 * k  # everything else above the mouth
    lips = {
        10: (-0.025, 0, 0),
        11: (0.025, 0, 0),
        12: (0, 0.001, 0.01),
        13: (0, -0.001, 0.01),
        14: (0, 0.008, 0.012),
        15: (0, -0.008, 0.012),
        16: (-0.012, 0.005, 0.008),
        17: (0.012, -0.005, 0.008),
    }
    for i, p in lips.items():
        t[i] = p
    return t


def _clip(si, qi):
    """(N60, V, 3): x of vertex 0 encodes the 60 fps frame index, y of vertex 1 the subject/sentence."""
    v = np.repeat(_template(si)[None], N60, 0).copy()
    v[:, 0, 0] = np.arange(N60) * 1e-3
    v[:, 1, 1] = si * 10 + qi
    return v


def _audio(n, rate):
    return (0.3 * np.sin(2 * np.pi * 220 * np.arange(n) / rate)).astype(np.float32)


@pytest.fixture
def raw(tmp_path):
    src = tmp_path / "raw"
    src.mkdir()
    rows, idx, audio = [], {}, {}
    for si, s in enumerate(SUBJECTS):
        idx[s], audio[s] = {}, {}
        for qi, q in enumerate(SENTENCES):
            start = len(rows) * N60
            rows.append(_clip(si, qi))
            idx[s][q] = {f: start + f for f in range(N60)}
            audio[s][q] = {"audio": (_audio(22000 * N60 // 60, 22000) * 32767).astype(np.int16), "sample_rate": 22000}
    np.save(src / "data_verts.npy", np.concatenate(rows).astype(np.float64))
    for name, obj in [
        ("subj_seq_to_idx.pkl", idx),
        ("raw_audio_fixed.pkl", audio),
        ("templates.pkl", {s: _template(i) for i, s in enumerate(SUBJECTS)}),
    ]:
        with open(src / name, "wb") as f:
            pickle.dump(obj, f, protocol=2)
    return src


@pytest.fixture
def processed(tmp_path):
    src = tmp_path / "proc"
    (src / "vertices_npy").mkdir(parents=True)
    (src / "wav").mkdir()
    for si, s in enumerate(SUBJECTS):
        for qi, q in enumerate(SENTENCES):
            np.save(src / "vertices_npy" / f"{s}_{q}.npy", _clip(si, qi).reshape(N60, -1))
            sf.write(src / "wav" / f"{s}_{q}.wav", _audio(22050 * N60 // 60, 22050), 22050)
    with open(src / "templates.pkl", "wb") as f:
        pickle.dump({s: _template(i) for i, s in enumerate(SUBJECTS)}, f)
    return src


@pytest.fixture
def lip_mask(tmp_path):
    p = tmp_path / "FLAME_masks.pkl"
    with open(p, "wb") as f:
        pickle.dump({"lips": LIPS.astype(np.int64), "eye_region": np.arange(3)}, f, protocol=2)
    return p


def _check_corpus(out):
    m = read_manifest(out)
    assert m.synthetic is False and m.fps == 30 and m.sample_rate == 16000
    ids = [s.id for s in m.speakers]
    assert ids == [
        "FaceTalk_170728_03272_TA",
        "FaceTalk_170904_00128_TA",
        "FaceTalk_170811_03275_TA",
        "FaceTalk_170809_00138_TA",
    ]
    assert [s.split for s in m.speakers] == ["train", "train", "val", "test"]
    assert [s.extra.get("onehot") for s in m.speakers] == [0, 1, None, None]
    assert sequence_names(out, ids[0]) == ["sentence01", "sentence21"]
    assert sequence_names(out, ids[2]) == ["sentence21"] and sequence_names(out, ids[3]) == ["sentence21"]
    si = SUBJECTS.index(ids[0])
    seq = read_sequence(out, ids[0], "sentence21")
    assert seq.vertices.shape == (N60 // 2, V, 3) and seq.vertices.dtype == np.float32
    np.testing.assert_allclose(seq.vertices[:, 0, 0], np.arange(0, N60, 2) * 1e-3, atol=1e-7)  # every 2nd frame
    assert seq.vertices[0, 1, 1] == pytest.approx(si * 10 + 1)  # right clip
    np.testing.assert_allclose(seq.template, _template(si), atol=1e-7)
    assert seq.audio.dtype == np.float32 and abs(len(seq.audio) - 16000 * N60 / 60) <= 2  # 16 kHz
    assert 0.2 < np.abs(seq.audio).max() < 0.4
    assert sum(1 for _ in iter_sequences(out)) == 6
    return m


def test_convert_raw(raw, lip_mask, tmp_path):
    out = tmp_path / "corpus_raw"
    VS.convert_vocaset(raw, out, lip_mask_path=lip_mask, progress=False)
    _check_corpus(out)
    topo = read_topology(out)
    assert topo.faces.shape == (0, 3)
    np.testing.assert_array_equal(topo.lip_vertices, LIPS)
    assert topo.inner_lip_pair.tolist() == [12, 13]
    assert topo.mouth_corners.tolist() == [10, 11]
    assert topo.template.shape == (V, 3)


def test_convert_processed_with_mesh(processed, lip_mask, tmp_path):
    obj = tmp_path / "flame.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1/1/1 2/2/2 3/3/3\nf 2 4 3 1\n")
    out = tmp_path / "corpus_proc"
    VS.convert_vocaset(processed, out, lip_mask_path=lip_mask, mesh_path=obj, progress=False)
    _check_corpus(out)
    topo = read_topology(out)
    assert topo.faces.tolist() == [[0, 1, 2], [1, 3, 2], [1, 2, 0]]


def test_split_and_helpers():
    split = VS.standard_split()
    assert list(split)[:8] == VS.TRAIN_SUBJECTS and len(split) == 12
    assert VS.in_standard_split("FaceTalk_170728_03272_TA", "sentence01")
    assert not VS.in_standard_split("FaceTalk_170811_03275_TA", "sentence20")
    assert VS.in_standard_split("FaceTalk_170811_03275_TA", "sentence40")
    assert not VS.in_standard_split("FaceTalk_170728_03272_TA", "sentence41")
    full = np.zeros((6, VS.NUM_VERTICES * 3))
    assert VS.to_30fps(full).shape == (3, VS.NUM_VERTICES, 3)
    a = VS.resample_audio(np.zeros(22000, np.int16), 22000)
    assert a.dtype == np.float32 and len(a) == 16000


def test_restricted_unpickler_refuses_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps({"lips": Evil()}))
    with pytest.raises(pickle.UnpicklingError):
        VS.safe_load_pickle(p)
    ok = tmp_path / "ok.pkl"
    ok.write_bytes(pickle.dumps({"a": np.arange(3), "b": [1, 2.0, "x"], "c": np.float32(2)}, protocol=5))
    d = VS.safe_load_pickle(ok)
    assert d["a"].tolist() == [0, 1, 2] and d["b"] == [1, 2.0, "x"] and d["c"] == 2


def test_cli_vocaset(raw, lip_mask, tmp_path):
    from typer.testing import CliRunner

    from imitator.cli import app

    out = tmp_path / "cli_out"
    r = CliRunner().invoke(
        app, ["vocaset", str(raw), str(out), "--lip-mask", str(lip_mask), "--inner-lip-pair", "14,15"]
    )
    assert r.exit_code == 0, r.output
    assert read_topology(out).inner_lip_pair.tolist() == [14, 15]
    assert len(read_manifest(out).speakers) == 4
